"""A faithful fake of the myArm m750 behind its serial port, at the byte level.

pymycobot's own code runs unchanged against it: ``install(fake)`` replaces the module-level
factories through which pymycobot opens its port (``pymycobot.myarm_api.setup_serial_connect``
for ``MyArmM``, ``pymycobot.myarmm_control.setup_serial_port`` for ``MyArmMControl``) with one
that returns ``fake.port``. The fake parses the frames pymycobot writes
(``FE FE LEN GENRE data… FA``; angles big-endian int16 × 100), answers as the arm does, and
keeps every frame it received (``fake.received``) so tests can assert what reached the wire.

The arm model is simple but honest: each joint moves at its commanded speed towards its target,
a STOP freezes every joint where it is, servo currents rise while moving, and the gripper meets
an optional object: past the contact reading the servo yields (it stops short of its target in
proportion to the object's stiffness) and its current grows with the squeeze. Faults can be
injected: a jammed joint, a servo status error, an over-current, a joint that stops answering
(reads 200°, as the firmware reports it), or a silent arm.

Used by the tests and by the app's dry run (``hardware.myarm.connect(config, fake=FakeMyArm())``).
"""

from __future__ import annotations

import contextlib
import struct
import threading
import time
from dataclasses import dataclass, field

HEADER = 0xFE
FOOTER = 0xFA

# genres (pymycobot.common.ProtocolCode); the fake answers these, ignores others (recorded)
GET_ANGLES = 0x20
SEND_ANGLE = 0x21
SEND_ANGLES = 0x22
STOP = 0x29
IS_MOVING = 0x2B
COBOTX_GET_ANGLE = 0x1C
IS_POWER_ON = 0x12
POWER_ON = 0x10
GET_ENCODERS = 0x3D
GET_JOINT_MIN_ANGLE = 0x4A
GET_JOINT_MAX_ANGLE = 0x4B
GET_GRIPPER_VALUE = 0x65
SET_GRIPPER_VALUE = 0x67
IS_GRIPPER_MOVING = 0x69
GET_SERVO_CURRENTS = 0xE2
GET_SERVO_VOLTAGES = 0xE3
GET_SERVO_STATUS = 0xE4
GET_SERVO_TEMPS = 0xE5
GET_SERVO_LASTPDI = 0xE6

STOCK_MIN_DEG = (-165, -60, -90, -150, -91, -150, -118)
STOCK_MAX_DEG = (165, 95, 75, 150, 88, 150, 2)
NO_COMMUNICATION_DEG = 200.0  # what the firmware reports for a joint it cannot reach
SERVO_OF_JOINT = (0, 1, 3, 4, 5, 6, 7)  # servo index (0-based) driving joints 1..7; 2 mirrors 1


def frame(genre: int, data: bytes = b"") -> bytes:
    return bytes([HEADER, HEADER, len(data) + 2, genre]) + data + bytes([FOOTER])


def int16s(values) -> bytes:
    return b"".join(struct.pack(">h", int(round(v))) for v in values)


@dataclass
class GripObject:
    """Something between the jaws: contact at ``contact_reading`` (gripper units); past it the
    servo reaches only ``compliance`` of the way to its target and draws
    ``current_ma_per_unit`` more current per unit of squeeze."""

    contact_reading: float
    compliance: float = 0.3
    current_ma_per_unit: float = 25.0


@dataclass
class FakeMyArm:
    """The arm behind the wire. ``firmware`` is ``"stock"`` (MyArmM: 7 joints, gripper is
    joint 7 in degrees) or ``"coordinate"`` (MyArmMControl: 6 joints, gripper value 0..100)."""

    firmware: str = "stock"
    top_speed_deg_s: float = 120.0  # joint speed at speed 100
    gripper_top_speed_per_s: float = 150.0  # gripper units per second at speed 100
    gripper_open_reading: float | None = None  # default: -115° (stock), 100 (coordinate)
    gripper_closed_reading: float | None = None  # default: 0° (stock), 0 (coordinate)
    idle_current_ma: float = 60.0
    moving_current_ma: float = 300.0
    protect_current_ma: float = 2500.0
    clock: object = time.monotonic
    received: list[bytes] = field(default_factory=list)
    unknown: list[bytes] = field(default_factory=list)

    def __post_init__(self):
        if self.firmware not in ("stock", "coordinate"):
            raise ValueError(f"firmware must be 'stock' or 'coordinate', got {self.firmware!r}")
        if self.gripper_open_reading is None:
            self.gripper_open_reading = -115.0 if self.firmware == "stock" else 100.0
        if self.gripper_closed_reading is None:
            self.gripper_closed_reading = 0.0
        self.angles = [0.0] * 6
        self.targets = [0.0] * 6
        self.speeds = [0.0] * 6
        self.gripper = -60.0 if self.firmware == "stock" else 50.0
        self.gripper_target = self.gripper
        self.gripper_speed = 0.0
        self.grip_object: GripObject | None = None
        self.status = [0] * 8
        self.current_override: dict[int, float] = {}
        self.jammed: set[int] = set()
        self.no_comm: set[int] = set()
        self.silent = False
        self.powered = True
        self._t = self.clock()
        self._lock = threading.Lock()
        self.port = FakeSerialPort(self)

    # -- fault injection ------------------------------------------------------------------
    def jam(self, joint: int) -> None:
        """Joint (1-based) stops moving: a collision, a stalled servo."""
        self.jammed.add(joint - 1)

    def set_servo_status(self, servo: int, code: int) -> None:
        """Servo (1-based, 1..8) reports a status byte (0 = normal)."""
        self.status[servo - 1] = code

    def set_current(self, servo: int, current_ma: float) -> None:
        self.current_override[servo - 1] = current_ma

    def lose_joint(self, joint: int) -> None:
        self.no_comm.add(joint - 1)

    # -- the motion model -----------------------------------------------------------------
    def _advance(self) -> None:
        now = self.clock()
        dt = max(0.0, now - self._t)
        self._t = now
        for i in range(6):
            if i in self.jammed:
                continue
            self.angles[i] = _step(self.angles[i], self.targets[i], self.speeds[i] * dt)
        goal = self._gripper_goal()
        self.gripper = _step(self.gripper, goal, self.gripper_speed * dt)

    def _closing_sign(self) -> float:
        return 1.0 if self.gripper_closed_reading > self.gripper_open_reading else -1.0

    def _squeeze(self, reading: float) -> float:
        """How far past contact (gripper units, >= 0) a reading is, in the closing direction."""
        if self.grip_object is None:
            return 0.0
        return max(0.0, self._closing_sign() * (reading - self.grip_object.contact_reading))

    def _gripper_goal(self) -> float:
        """Where the servo settles: its target, or short of it when it squeezes the object."""
        past = self._squeeze(self.gripper_target)
        if past <= 0.0:
            return self.gripper_target
        return self.grip_object.contact_reading + self._closing_sign() * self.grip_object.compliance * past

    def _moving(self) -> bool:
        arm = any(abs(self.angles[i] - self.targets[i]) > 1e-6 for i in range(6) if i not in self.jammed)
        return arm or abs(self.gripper - self._gripper_goal()) > 1e-6

    def currents_ma(self) -> list[float]:
        out = []
        for s in range(8):
            joint = SERVO_OF_JOINT.index(s) if s in SERVO_OF_JOINT else 1  # servo 3 mirrors joint 2
            if joint < 6:
                moving = abs(self.angles[joint] - self.targets[joint]) > 1e-6
                c = self.idle_current_ma + (self.moving_current_ma if moving else 0.0)
                if joint in self.jammed and moving:
                    c = self.protect_current_ma * 0.8  # pushing against the obstacle
            else:
                squeeze = self._squeeze(self.gripper)
                c = self.idle_current_ma + (self.grip_object.current_ma_per_unit * squeeze if squeeze else 0.0)
                if abs(self.gripper - self._gripper_goal()) > 1e-6:
                    c += self.moving_current_ma / 3
            out.append(self.current_override.get(s, c))
        return out

    def stop(self) -> None:
        self.targets = list(self.angles)
        self.gripper_target = self.gripper

    # -- the protocol ---------------------------------------------------------------------
    def handle(self, request: bytes) -> bytes | None:
        """The reply to one complete frame, or None (no reply, as the arm for set commands)."""
        with self._lock:
            self.received.append(request)
            self._advance()
            genre, data = request[3], request[4:-1]
            if self.silent:
                return None
            reply = self._answer(genre, data)
            if reply is None and self.firmware == "coordinate" and genre in _COORDINATE_ACKED:
                reply = frame(genre, b"\x01")  # MyArmMControl waits for an acknowledgement
            return reply

    def _answer(self, genre: int, data: bytes) -> bytes | None:
        stock = self.firmware == "stock"
        if genre == GET_ANGLES:
            angles = [NO_COMMUNICATION_DEG if i in self.no_comm else a for i, a in enumerate(self.angles)]
            if stock:
                angles.append(self.gripper)
            return frame(genre, int16s(a * 100 for a in angles))
        if genre == COBOTX_GET_ANGLE and stock:
            j = data[0] - 1
            value = self.gripper if j == 6 else self.angles[j]
            return frame(genre, int16s([value * 100]))
        if genre == SEND_ANGLE:
            self._set_target(data[0] - 1, struct.unpack(">h", data[1:3])[0] / 100, data[3])
            return None
        if genre == SEND_ANGLES:
            n = 7 if stock else 6
            values = struct.unpack(f">{n}h", data[: 2 * n])
            for j, v in enumerate(values):
                self._set_target(j, v / 100, data[2 * n])
            return None
        if genre == SET_GRIPPER_VALUE and not stock:
            self._set_gripper(float(data[0]), data[1])
            return None
        if genre == GET_GRIPPER_VALUE and not stock:
            return frame(genre, int16s([round(self.gripper)]))
        if genre == STOP:
            self.stop()
            return None
        if genre in (IS_MOVING, IS_GRIPPER_MOVING):
            return frame(genre, bytes([int(self._moving())]))
        if genre == IS_POWER_ON:
            return frame(genre, bytes([int(self.powered)]))
        if genre == POWER_ON:
            self.powered = True
            return frame(genre, b"\x01")
        if genre == GET_SERVO_CURRENTS:
            return frame(genre, int16s(self.currents_ma()))
        if genre == GET_SERVO_LASTPDI:
            return frame(genre, int16s([self.protect_current_ma] * 8))
        if genre == GET_SERVO_STATUS:
            return frame(genre, bytes(self.status))
        if genre == GET_SERVO_TEMPS:
            return frame(genre, bytes([32] * 8))
        if genre == GET_SERVO_VOLTAGES:
            return frame(genre, bytes([120] * 8))
        if genre in (GET_JOINT_MIN_ANGLE, GET_JOINT_MAX_ANGLE) and stock:
            limits = STOCK_MIN_DEG if genre == GET_JOINT_MIN_ANGLE else STOCK_MAX_DEG
            return frame(genre, int16s(v * 100 for v in limits))
        if genre == GET_ENCODERS:  # 2048 at zero, 4096 counts a turn; servo 3 mirrors servo 2
            per_servo = [self.angles[0], self.angles[1], -self.angles[1], *self.angles[2:], self.gripper]
            return frame(genre, int16s(2048 + a * 4096 / 360 for a in per_servo))
        if genre not in _COORDINATE_ACKED:
            self.unknown.append(bytes([genre]) + data)
        return None

    def _set_target(self, j: int, angle_deg: float, speed: int) -> None:
        if j == 6:
            self._set_gripper(angle_deg, speed)
            return
        self.targets[j] = angle_deg
        self.speeds[j] = self.top_speed_deg_s * max(1, min(100, speed)) / 100

    def _set_gripper(self, reading: float, speed: int) -> None:
        self.gripper_target = reading
        self.gripper_speed = self.gripper_top_speed_per_s * max(1, min(100, speed)) / 100

    # -- convenience for tests ------------------------------------------------------------
    def frames_of(self, genre: int) -> list[bytes]:
        return [f for f in self.received if f[3] == genre]

    def clear(self) -> None:
        """Forget what was received (the arm's state is kept)."""
        self.received.clear()
        self.unknown.clear()
        self.port.written.clear()


_COORDINATE_ACKED = {SEND_ANGLE, SEND_ANGLES, SET_GRIPPER_VALUE, STOP}


def _step(x: float, target: float, max_step: float) -> float:
    if abs(target - x) <= max_step:
        return target
    return x + max_step * (1.0 if target > x else -1.0)


class FakeSerialPort:
    """The part of ``serial.Serial`` that pymycobot uses. Writes are parsed into frames as
    they arrive; replies are queued for ``read``. A read on an empty queue waits a little (as a
    real port waits up to its timeout) and returns b""."""

    def __init__(self, arm: FakeMyArm, port: str = "/dev/fake-myarm", baudrate=1000000, timeout=0.1):
        self.arm = arm
        self.port = port
        self.baudrate = baudrate
        self.timeout = timeout
        self.rts = False
        self.is_open = True
        self.written = bytearray()
        self._incoming = bytearray()
        self._pending = bytearray()

    def open(self):
        self.is_open = True

    def close(self):
        self.is_open = False

    def isOpen(self):  # noqa: N802 (pyserial's old name, used by pymycobot)
        return self.is_open

    @property
    def in_waiting(self) -> int:
        return len(self._incoming)

    def inWaiting(self):  # noqa: N802
        return len(self._incoming)

    def reset_input_buffer(self):
        self._incoming.clear()

    def flush(self):
        pass

    def write(self, data) -> int:
        raw = bytes(bytearray(data))
        self.written += raw
        self._pending += raw
        for request in self._frames():
            reply = self.arm.handle(request)
            if reply:
                self._incoming += reply
        return len(raw)

    def _frames(self):
        """Complete frames out of the pending bytes; junk before a header is dropped."""
        buf = self._pending
        while True:
            start = buf.find(bytes([HEADER, HEADER]))
            if start < 0:
                del buf[:max(0, len(buf) - 1)]
                return
            del buf[:start]
            if len(buf) < 3 or len(buf) < buf[2] + 3:
                return
            n = buf[2] + 3
            request = bytes(buf[:n])
            del buf[:n]
            if request[-1] == FOOTER:
                yield request
            else:
                self.arm.unknown.append(b"bad frame " + request)

    def read(self, size: int = 1) -> bytes:
        if not self._incoming:
            time.sleep(min(self.timeout or 0.0, 0.001))
            return b""
        out = bytes(self._incoming[:size])
        del self._incoming[:size]
        return out


_install_lock = threading.Lock()


@contextlib.contextmanager
def install(fake: FakeMyArm):
    """While active, pymycobot's MyArmM and MyArmMControl open ``fake.port`` instead of a
    serial port (the factories are only called in their constructors)."""
    import pymycobot.myarm_api as stock_api  # noqa: PLC0415 (pymycobot is optional: lazy)
    import pymycobot.myarmm_control as coordinate_api  # noqa: PLC0415

    def factory(port, baudrate, timeout=None):
        fake.port.port, fake.port.baudrate, fake.port.timeout = port, baudrate, timeout
        fake.port.open()
        return fake.port

    with _install_lock:
        saved = stock_api.setup_serial_connect, coordinate_api.setup_serial_port
        stock_api.setup_serial_connect = factory
        coordinate_api.setup_serial_port = factory
        try:
            yield fake
        finally:
            stock_api.setup_serial_connect, coordinate_api.setup_serial_port = saved

"""The measurement log survives a crash: a writer process killed with SIGKILL at random points,
then a power cut simulated on top of it.

The child appends readings and prints ``ack i`` after each ``append`` returns (what a session
reports to the user as recorded). It also reports, from inside ``os.fsync``, how many bytes of
the log the disk is known to hold (``synced N``). SIGKILL alone loses nothing the kernel has
accepted, so the parent then plays the power cut: the bytes past the last fsync may or may not
have reached the disk, so the file is cut at a random offset between the last synced size and
its current size (a torn row included). Reopening the log must then give every acknowledged
reading, each exactly as written, and nothing else. Without the fsync in ``append`` the synced
size stays at the header and the acknowledged rows are lost: this test fails.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import warnings

import pytest

from labcore.core.data import MeasurementLog, TornRowWarning

CHILD = r"""
import os, sys
log_path = os.path.realpath(sys.argv[1])
real_fsync = os.fsync

def fsync(fd):
    real_fsync(fd)
    if os.path.realpath(f"/proc/self/fd/{fd}") == log_path:
        print("synced", os.fstat(fd).st_size, flush=True)

os.fsync = fsync
from labcore.core.data import MeasurementLog
log = MeasurementLog(log_path)
print("ready", flush=True)
for i in range(100000):
    loc = "+X:center" if i % 2 == 0 else "-X:center"
    log.append(f"S{i // 2}", "G20", loc, 1, 1.0 + (i % 997) / 100.0)
    print("ack", i, flush=True)
"""


def _depth(i: int) -> float:
    return 1.0 + (i % 997) / 100.0


def _run_and_kill(path, n_acks: int, env) -> tuple[int, int]:
    """Start the writer, SIGKILL it once it has acknowledged ``n_acks`` readings (it keeps
    writing meanwhile, so the kill lands anywhere in its loop); (acked, synced size)."""
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE, text=True, env=env)
    acked, synced = 0, 0
    try:
        for line in proc.stdout:
            word, _, arg = line.partition(" ")
            if word == "synced":
                synced = int(arg)
            elif word == "ack":
                acked = int(arg) + 1
                if acked >= n_acks:
                    proc.send_signal(signal.SIGKILL)
                    break
        rest = proc.stdout.read()  # what the child printed before it died
    finally:
        proc.kill()
        proc.wait(timeout=30)
    for line in rest.splitlines():
        word, _, arg = line.partition(" ")
        if word == "synced":
            synced = int(arg)
        elif word == "ack":
            acked = int(arg) + 1
    return acked, synced


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/fd")
@pytest.mark.parametrize("seed", range(6))
def test_log_survives_sigkill_and_power_cut(tmp_path, seed):
    rng = random.Random(seed)
    path = tmp_path / "session.csv"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    acked, synced = _run_and_kill(path, rng.randint(1, 40), env)
    size = path.stat().st_size
    assert acked >= 1 and synced <= size
    cut = rng.randint(synced, size)  # the power cut: unsynced bytes may be partly lost
    with open(path, "r+b") as f:
        f.truncate(cut)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TornRowWarning)  # a torn row is expected when cut mid-row
        log = MeasurementLog(path)
    df = log.readings()
    assert len(df) >= acked, f"acknowledged {acked} readings, {len(df)} survived (synced {synced} of {size} bytes)"
    for i, row in enumerate(df.itertuples()):  # exactly what was written, in order, nothing else
        assert (row.sample, row.location, row.depth_mm) == (
            f"S{i // 2}", "+X:center" if i % 2 == 0 else "-X:center", _depth(i))
    # and the session resumes on the repaired file
    log.append("resumed", "G20", "+X:center", 1, 2.0)
    assert len(MeasurementLog(path).readings()) == len(df) + 1

"""Our m750 kinematics against SAPIEN's Pinocchio model: FK agreement, IK success and time,
and the time of one joint move through pymycobot and the byte-level fake.

    python bench/kinematics.py [--n 300]

IK targets are FK of random joint vectors inside the limits; the seed is the true joints
perturbed by N(0, 0.3 rad) (a nearby current pose, as on the bench) and, separately, the
zero pose (a cold start). Success: within 0.1 mm and 0.06° of the target.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hardware.fake_myarm import FakeMyArm  # noqa: E402
from hardware.kinematics import Unreachable, m750, pose_error  # noqa: E402
from hardware.myarm import connect, dry_run_config  # noqa: E402
from sim.m750 import urdf_path  # noqa: E402


def _ours(k, targets, seeds):
    ok, t0 = 0, time.perf_counter()
    for T, seed in zip(targets, seeds):
        try:
            k.ik(T, seed)
            ok += 1
        except Unreachable:
            pass
    return ok, (time.perf_counter() - t0) / len(targets)


def _pinocchio(pm, tcp, k, targets, seeds):
    import sapien  # noqa: PLC0415 (SAPIEN only for the comparison)

    ok, t0 = 0, time.perf_counter()
    mask = np.array([1] * 6 + [0, 0], dtype=np.int32)
    for T, seed in zip(targets, seeds):
        q, success, _ = pm.compute_inverse_kinematics(tcp, sapien.Pose(T), initial_qpos=np.r_[seed, 0, 0],
                                                      active_qmask=mask, max_iterations=1000)
        e = pose_error(k.fk(np.asarray(q)[:6]), T)
        ok += bool(np.linalg.norm(e[:3]) < 1e-4 and np.linalg.norm(e[3:]) < 1e-3
                   and k.within_limits(np.asarray(q)[:6]))
    return ok, (time.perf_counter() - t0) / len(targets)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=300)
    args = ap.parse_args()
    import sapien  # noqa: PLC0415

    k = m750("G20")
    rng = np.random.default_rng(0)
    qs = [rng.uniform(k.lower_rad, k.upper_rad) for _ in range(args.n)]
    targets = [k.fk(q) for q in qs]
    near = [np.clip(q + rng.normal(0, 0.3, 6), k.lower_rad, k.upper_rad) for q in qs]
    cold = [np.zeros(6)] * args.n

    scene = sapien.Scene([sapien.physx.PhysxCpuSystem()])
    loader = scene.create_urdf_loader()
    loader.fix_root_link = True
    robot = loader.load(str(urdf_path("G20")))
    pm = robot.create_pinocchio_model()
    tcp = [link.name for link in robot.get_links()].index("tcp")

    t0 = time.perf_counter()
    for q in qs:
        k.fk(q)
    t_fk = (time.perf_counter() - t0) / args.n
    worst = 0.0
    for q in qs:
        pm.compute_forward_kinematics(np.r_[q, 0, 0])
        worst = max(worst, np.abs(pm.get_link_pose(tcp).to_transformation_matrix() - k.fk(q)).max())
    print(f"FK: {t_fk * 1e6:.0f} µs per call; largest difference to Pinocchio {worst:.1e} (float32)")
    for name, seeds in (("near seed", near), ("cold start", cold)):
        ok, t = _ours(k, targets, seeds)
        ok_p, t_p = _pinocchio(pm, tcp, k, targets, seeds)
        print(f"IK {name:10s}: ours {ok}/{args.n} in {t * 1e3:.1f} ms each; "
              f"Pinocchio {ok_p}/{args.n} in {t_p * 1e3:.2f} ms each")

    warnings.filterwarnings("ignore", category=DeprecationWarning)
    fake = FakeMyArm(top_speed_deg_s=120.0)
    arm, _ = connect(dry_run_config(), fake=fake)
    t0 = time.perf_counter()
    arm.move_joints(np.radians([0, 20, -30, 0, 40, 0]), speed_fraction=0.5, timeout_s=5.0)
    n_frames = len(fake.received)
    print(f"a 40° joint move at half speed through pymycobot + fake: {time.perf_counter() - t0:.2f} s "
          f"(fake arm at 60°/s), {n_frames} frames on the wire")


if __name__ == "__main__":
    main()

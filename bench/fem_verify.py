"""Verification report of the FE engine (sim/): prints tables, takes a few minutes.

    python bench/fem_verify.py            # all checks
    python bench/fem_verify.py a c        # only some of them

(a) homogeneous block, frictionless platens on the whole ±X faces (uniaxial stress) against
    F = E·A·ε and the exact hyperelastic uniaxial solution;
(b) mesh convergence of the G20 X:center jaw force at 1.3 mm per jaw (homogeneous, sphere
    r = 20, and the thin-walled cube cavity), default mesh against the finest affordable;
(c) force-controlled homogeneous depth at 7.5 N, G20 and G25, beside the analytic h_flat;
(d) symmetric sub-models against full models: the same mesh unfolded (checks the mirror
    BCs to round-off) and an independently meshed full cube (checks within discretisation);
(e) sealed air in the cube cavity.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from labcore.core.geometry import REFERENCE_CUBES, NoCavity  # noqa: E402
from labcore.core.locations import GRIPPERS, Gripper  # noqa: E402
from sim.analytic import h_flat, rigid_punch_depth, uniaxial_force_linear, uniaxial_force_neo_hooke  # noqa: E402
from sim.fem import Material, SolverSettings  # noqa: E402
from sim.grasp import GraspModel  # noqa: E402
from sim.mesh import MeshSettings, unfold  # noqa: E402

DEFAULT = MeshSettings()
FEM_MD = {"M_full": 12.72, "M_sphere": 3.84}  # design/fem.md, octant h = 1 mm


def table(title, header, rows):
    print(f"\n{title}")
    widths = [max(len(str(h)), *(len(str(r[i])) for r in rows)) for i, h in enumerate(header)]
    print("  ".join(str(h).rjust(w) for h, w in zip(header, widths)))
    for r in rows:
        print("  ".join(str(c).rjust(w) for c, w in zip(r, widths)))


def check_a():
    m = Material()
    platen = Gripper("platen", 50.0)
    gm = GraspModel(NoCavity(), platen, "X:center", MeshSettings(h_bulk=8, h_jaw=8, h_jaw_edge=8),
                    stick=False, solver=SolverSettings(rtol=1e-10))
    rows = []
    for s in (0.1, 0.5, 2.5, 5.0):
        r = gm.squeeze(s)
        eps = s / 50
        lin = uniaxial_force_linear(m, 2500.0, eps)
        nh = uniaxial_force_neo_hooke(m, 2500.0, 1 - eps)
        rows.append((f"{100 * eps:.1f} %", f"{r.force_n:.5f}", f"{lin:.5f}", f"{100 * (r.force_n / lin - 1):+.3f} %",
                     f"{nh:.5f}", f"{100 * (r.force_n / nh - 1):+.1e} %"))
    table("(a) uniaxial block, 50 mm cube, frictionless platens (octant, %d tets)" % r.elements,
          ["strain", "F_FE (N)", "E·A·ε", "vs linear", "exact NH", "vs exact"], rows)


def convergence(name, factors, squeeze=2.6):
    cav = REFERENCE_CUBES[name].cavity
    res = []
    for f in factors:
        t = time.perf_counter()
        r = GraspModel(cav, "G20", "X:center", DEFAULT.scaled(f)).squeeze(squeeze)
        res.append((f, r, time.perf_counter() - t))
    finest = res[-1][1].force_n
    rows = [(f"{f:.2f}" + (" (default)" if f == 1.0 else ""), r.elements, r.nodes, f"{r.force_n:.4f}",
             f"{100 * (r.force_n / finest - 1):+.2f} %", f"{dt:.1f}") for f, r, dt in res]
    ref = FEM_MD.get(name)
    title = f"(b) {name}: G20 X:center, 1.3 mm per jaw, {res[0][1].model} model"
    if ref:
        title += f" (fem.md converged: {ref} N)"
    table(title, ["size factor", "tets", "nodes", "F (N)", "vs finest", "s"], rows)


def check_b():
    convergence("M_full", [2.0, 1.4, 1.0, 0.7, 0.5, 0.4])
    convergence("M_sphere", [2.0, 1.4, 1.0, 0.8, 0.6, 0.45])
    convergence("M_cube", [1.4, 1.0, 0.8, 0.6])
    convergence("M_cuboid", [1.4, 1.0, 0.6])
    convergence("M_pyramid", [1.4, 1.0, 0.6])


def check_c():
    rows = []
    m = Material()
    for g in ("G20", "G25"):
        grip = GRIPPERS[g]
        t = time.perf_counter()
        r = GraspModel(NoCavity(), g, "X:center").squeeze_to_force(7.5)
        rows.append((g, f"{r.force_n:.4f}", f"{r.depth_plus_mm:.4f}", f"{r.depth_minus_mm:.4f}",
                     f"{h_flat(grip.jaw_mm, 7.5, m):.3f}", f"{rigid_punch_depth(grip.jaw_mm, 7.5, m):.3f}",
                     {"G20": 0.767, "G25": 0.577}[g], r.newton_iterations, f"{time.perf_counter() - t:.1f}"))
    table("(c) homogeneous cube, force-controlled at 7.5 N, X:center (default mesh)",
          ["gripper", "F (N)", "depth+ (mm)", "depth- (mm)", "h_flat", "rigid punch", "fem.md", "Newton it", "s"], rows)


def _pair(cav, group, settings):
    sub = GraspModel(cav, "G20", group, settings)
    rs = sub.squeeze(2.6)
    unf = GraspModel(cav, "G20", group, settings, mesh=unfold(sub.mesh, sub.jaws)).squeeze(2.6)
    full = GraspModel(cav, "G20", group, MeshSettings(**{**settings.to_dict(), "use_symmetry": False})).squeeze(2.6)
    return rs, unf, full


def check_d():
    rows = []
    s = DEFAULT.scaled(1.4)  # the full models are 4-8x larger: keep them affordable
    for name, group in (("M_full", "X:center"), ("M_sphere", "X:off:+Z"), ("M_pyramid", "X:center"),
                        ("M_pyramid", "Y:center")):
        rs, unf, full = _pair(REFERENCE_CUBES[name].cavity, group, s)
        rows.append((name, group, rs.model, f"{rs.force_n:.4f}", f"{rs.depth_plus_mm:.4f}",
                     f"{abs(unf.force_n / rs.force_n - 1):.1e}", f"{full.force_n:.4f}", f"{full.depth_plus_mm:.4f}",
                     f"{100 * (full.force_n / rs.force_n - 1):+.2f} %"))
    table("(d) sub-model vs full model, G20, 1.3 mm per jaw (size factor 1.4)",
          ["cube", "group", "sub", "F sub", "depth+ sub", "|unfolded/sub-1|", "F full (own mesh)", "depth+ full", "full vs sub"],
          rows)


def check_e():
    rows = []
    cav = REFERENCE_CUBES["M_cube"].cavity
    for sealed in (False, True):
        gm = GraspModel(cav, "G20", "X:center", material=Material(sealed_air=sealed))
        for s in (2.6, 12.0):
            r = gm.squeeze(s)
            rows.append(("sealed" if sealed else "open", s / 2, f"{r.force_n:.4f}", f"{r.cavity_volume_mm3:.0f}",
                         f"{1000 * r.gauge_pressure_mpa:.3f}", r.newton_iterations))
    table("(e) M_cube G20 X:center with air sealed in the cavity (V0 = 64000 mm³, p0 = 101.325 kPa)",
          ["air", "depth/jaw (mm)", "F (N)", "V cavity (mm³)", "gauge (kPa)", "Newton it (cum.)"], rows)


if __name__ == "__main__":
    wanted = sys.argv[1:] or list("abcde")
    print(f"default MeshSettings: {DEFAULT.to_dict()}")
    for k in wanted:
        t = time.perf_counter()
        globals()[f"check_{k}"]()
        print(f"   [{time.perf_counter() - t:.0f} s]")

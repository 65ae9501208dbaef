"""Meshing: every cavity family, symmetry detection, mirroring, gmsh hygiene (fast)."""

import os

import numpy as np
import pytest

from labcore.core.geometry import CubeCavity, Cuboid, Ellipsoid, NoCavity, Pyramid, Sphere
from labcore.core.locations import parse_group
from sim.fem import enclosed_volume
from sim.grasp import jaw_layout
from sim.mesh import MeshSettings, build_mesh, mirror_full, symmetry_axes, unfold

COARSE = MeshSettings().scaled(2.0)


def _cavity_volume(mesh):
    return 2 ** len(mesh.sym_axes) * enclosed_volume(mesh.points, mesh.cavity_faces)[0]


def _mesh_volume(points, cells):
    p = points[cells[:, :4]]
    return np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0]).sum() / 6


PYRAMIDS = [Pyramid(c=-20.0 * s, b1=20.0, b2=20.0, h=40.0, axis=a, sign=s) for a in range(3) for s in (1, -1)]


@pytest.mark.parametrize(
    "cavity",
    [Sphere(20.0), CubeCavity(20.0, 20.0), Cuboid(20.0, 15.0, 20.0), Cuboid(3.0, 23.5, 3.0),
     CubeCavity(10.0, 18.0, (2.0, 0.0, 0.0)), Pyramid(5.0, 10.0, 6.0, 15.0, 2, -1),
     Ellipsoid(20.0, 15.0, 18.0), Ellipsoid(8.0, 20.0, 12.0, (0.0, 1.0, -3.0))] + PYRAMIDS,
    ids=str,
)
def test_every_family_meshes_with_the_right_cavity(cavity):
    mesh = build_mesh(cavity, jaw_layout("G20", "X:center"), COARSE)
    vol = _cavity_volume(mesh)
    # planar cavities are exact; the faceted sphere and ellipsoid lose < 1 %
    rel = 1e-2 if cavity.SMOOTH else 1e-6
    assert vol == pytest.approx(cavity.volume(), rel=rel)
    solid = _mesh_volume(mesh.points, mesh.cells) * 2 ** len(mesh.sym_axes)
    assert solid == pytest.approx(50.0**3 - vol, rel=1e-9)


def test_small_off_centre_sphere_is_resolved():
    cav = Sphere(8.0, (5.0, -3.0, 2.0))
    mesh = build_mesh(cav, jaw_layout("G25", "Z:off:-X"), COARSE)
    assert mesh.model == "full"
    assert _cavity_volume(mesh) == pytest.approx(cav.volume(), rel=1e-2)


@pytest.mark.parametrize(
    "cavity, group, axes",
    [
        (NoCavity(), "X:center", (0, 1, 2)),
        (Sphere(20.0), "Y:edge:+Z", (0, 1)),  # offset along Z breaks Z
        (Sphere(20.0), "Z:off:-X", (1, 2)),
        (Pyramid(-20.0, 20.0, 20.0, 40.0, 1, 1), "X:center", (0, 2)),  # not symmetric in Y
        (Pyramid(-20.0, 20.0, 20.0, 40.0, 1, 1), "Y:center", (0, 2)),  # squeeze axis needs the cavity
        (Pyramid(-20.0, 20.0, 20.0, 40.0, 1, 1), "Y:off:+X", (2,)),
        (CubeCavity(10.0, 18.0, (2.0, 0.0, 0.0)), "Z:center", (1, 2)),
    ],
)
def test_symmetry_axes(cavity, group, axes):
    assert symmetry_axes(cavity, jaw_layout("G20", group)) == axes


def test_edge_jaw_reaches_the_cube_edge():
    jaws = jaw_layout("G20", "X:edge:+Y")
    lo, hi = jaws.footprint(+1)
    assert hi[1] == pytest.approx(25.0) and lo[1] == pytest.approx(5.0)
    mesh = build_mesh(NoCavity(), jaws, COARSE)
    pts = mesh.points[mesh.jaw_nodes[+1]]
    assert pts[:, 1].max() == pytest.approx(25.0) and pts[:, 1].min() == pytest.approx(5.0)
    assert np.allclose(pts[:, 0], 25.0)


def test_mirror_back_to_the_full_cube():
    cav = Sphere(20.0)
    jaws = jaw_layout("G20", "X:center")
    mesh = build_mesh(cav, jaws, COARSE)
    assert mesh.model == "octant"
    pts, cells = mirror_full(mesh.points, mesh.cells, mesh.sym_axes)
    assert _mesh_volume(pts, cells) == pytest.approx(8 * _mesh_volume(mesh.points, mesh.cells), rel=1e-12)
    full = unfold(mesh, jaws)
    assert full.model == "full" and len(full.jaw_nodes) == 2
    assert np.all(full.face_kind != "sym")
    assert _cavity_volume(full) == pytest.approx(_cavity_volume(mesh), rel=1e-12)
    # every tet positively oriented after mirroring (the reflection flips orientation)
    p = pts[cells[:, :4]]
    vol = np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0])
    assert np.all(vol > 0)


def test_gmsh_is_repeatable_and_left_finalized():
    import gmsh

    jaws = jaw_layout("G20", "X:center")
    a = build_mesh(Sphere(20.0), jaws, COARSE)
    b = build_mesh(Sphere(20.0), jaws, COARSE)
    assert np.array_equal(a.cells, b.cells) and np.allclose(a.points, b.points)
    assert not gmsh.isInitialized()


def test_settings_are_hashable_and_serialisable():
    s = MeshSettings(h_bulk=5.0)
    assert MeshSettings.from_dict(s.to_dict()) == s
    assert hash(s) == hash(MeshSettings(h_bulk=5.0))
    with pytest.raises(ValueError, match="h_jaw"):
        MeshSettings(h_jaw=0.0)


def test_infeasible_cavity_is_refused():
    with pytest.raises(ValueError, match="wall"):
        build_mesh(Sphere(24.9), jaw_layout("G20", "X:center"), COARSE)


def test_group_parsing_passthrough():
    assert jaw_layout("G25", parse_group("Z:edge:-Y")).centers[1] == (0.0, -12.5, -25.0)


def test_row_keys_sort_and_group_rows_as_unique_axis0():
    """The mesher's one-int64-per-row keys (a speed-up of np.unique(axis=0)) give the same
    unique rows, first indices, inverse and counts, and the same boundary of a real mesh."""
    from sim.mesh import TET_FACES, _row_keys, boundary_faces

    rows = np.random.default_rng(0).integers(0, 50, size=(4000, 3))
    want = np.unique(rows, axis=0, return_index=True, return_inverse=True, return_counts=True)
    _, first, inv, counts = np.unique(_row_keys(rows, 50), return_index=True, return_inverse=True,
                                      return_counts=True)
    assert np.array_equal(rows[first], want[0])
    for got, ref in zip((first, inv.ravel(), counts), want[1:]):
        assert np.array_equal(got, np.ravel(ref))
    mesh = build_mesh(Sphere(20.0), jaw_layout("G20", "X:center"), COARSE)
    tri = np.sort(mesh.cells[:, TET_FACES].reshape(-1, 3), axis=1)
    _, idx, n = np.unique(tri, axis=0, return_index=True, return_counts=True)
    faces = boundary_faces(mesh.cells)
    assert np.array_equal(faces[:, :3], mesh.cells[:, TET_FACES].reshape(-1, 3)[idx[n == 1]])
    p = mesh.points  # each face's mid-edge nodes lie halfway along its edges (a,b), (b,c), (c,a)
    for j, (a, b) in enumerate(((0, 1), (1, 2), (2, 0))):
        assert np.allclose(p[faces[:, 3 + j]], 0.5 * (p[faces[:, a]] + p[faces[:, b]]))
    with pytest.raises(OverflowError):
        _row_keys(rows, 3_000_000)


def test_meshing_leaves_sigpipe_ignored():
    """gmsh's initialisation resets SIGPIPE to 'terminate'; a write to a closed pipe after a
    mesh must raise BrokenPipeError, not kill the process (the full test run died with 141)."""
    import signal

    from sim.mesh import _Gmsh

    def ignored() -> bool:
        with open("/proc/self/status") as f:
            mask = next(int(line.split()[1], 16) for line in f if line.startswith("SigIgn"))
        return bool(mask >> (int(signal.SIGPIPE) - 1) & 1)

    if not os.path.exists("/proc/self/status"):
        pytest.skip("needs Linux's /proc to read the signal disposition")
    assert ignored()
    with _Gmsh():
        pass
    assert ignored()

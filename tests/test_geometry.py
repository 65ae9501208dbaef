import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from labcore.core.cavity_syntax import cavity_label
from labcore.core.geometry import (PYRAMID_ORIENTATIONS, REFERENCE_CUBES, SIDE, CavitySyntaxError, CubeCavity, Cuboid,
                                   Ellipsoid, NoCavity, Pyramid, Sphere, cavity_from_dict, cavity_to_dict,
                                   format_cavity, iou, parse_cavity, solid_mesh, surface_distance)

ALL_REFERENCE = [r.cavity for r in REFERENCE_CUBES.values()]
SHAPES = [Sphere(12.0, (3.0, -2.0, 1.0)), CubeCavity(15.0, 9.0), Cuboid(20.0, 15.0, 20.0),
          Ellipsoid(20.0, 15.0, 18.0)] + [
    Pyramid(-5.0 * s, 18.0, 12.0, 30.0, a, s) for a, s in PYRAMID_ORIENTATIONS
]


def brute_force_distance(cavity, points):
    """Distance to a densely sampled surface: an independent route to |sdf| (outside points)."""
    mesh = cavity.surface_mesh()
    for _ in range(4):
        mesh = mesh.subdivide()
    import trimesh

    samples, _ = trimesh.sample.sample_surface(mesh, 300_000, seed=3)
    return cKDTree(np.vstack([samples, mesh.vertices])).query(points)[0]


@pytest.mark.parametrize("cavity", SHAPES, ids=str)
def test_distance_matches_brute_force_on_the_cube_surface(cavity):
    rng = np.random.default_rng(1)
    faces = rng.uniform(-25, 25, (60, 3))
    axis = rng.integers(0, 3, 60)
    faces[np.arange(60), axis] = rng.choice([-25.0, 25.0], 60)  # points on the cube's faces
    d = cavity.distance_outside(faces)
    bf = brute_force_distance(cavity, faces)
    assert np.max(np.abs(d - bf)) < 0.15  # the sampling resolution of the brute force


@pytest.mark.parametrize("cavity", SHAPES + ALL_REFERENCE[1:], ids=str)
def test_volume_equals_mesh_volume(cavity):
    mesh = cavity.surface_mesh()
    assert mesh.is_watertight
    if isinstance(cavity, (Sphere, Ellipsoid)):
        # an inscribed icosphere (20·4⁴ facets) holds slightly less than the ball
        assert 0 < 1 - mesh.volume / cavity.volume() < 3e-3
    else:
        assert mesh.volume == pytest.approx(cavity.volume(), rel=1e-9)
    solid = solid_mesh(cavity)
    assert solid.is_watertight
    assert solid.volume == pytest.approx(SIDE**3 - mesh.volume, rel=1e-6)


def test_sdf_signs_and_hand_values():
    s = Sphere(20.0)
    assert s.sdf([[25, 0, 0], [0, 0, 0]]) == pytest.approx([5.0, -20.0])
    b = Cuboid(20.0, 15.0, 20.0)
    assert b.sdf([[0, 25, 0], [25, 25, 0], [0, 0, 0]]) == pytest.approx([10.0, math.hypot(5, 10), -15.0])
    p = REFERENCE_CUBES["M_pyramid"].cavity
    # the side plane through (20, -20) and the apex (0, 20): normal (2, 1)/√5
    assert p.sdf([[25, 0, 0]])[0] == pytest.approx((2 * 5 + 1 * 20) / math.sqrt(5))
    assert p.sdf([[0, -25, 0], [0, 25, 0]]) == pytest.approx([5.0, 5.0])
    assert p.sdf([[0, 0, 0]])[0] < 0
    assert np.all(np.isinf(NoCavity().sdf(np.zeros((3, 3)))))


def test_reference_cubes_ground_truth():
    r = REFERENCE_CUBES
    assert str(r["M_pyramid"].cavity) == "pyramid:base=40,h=40,offset=-20,apex=+Y"
    assert r["M_cuboid"].cavity.volume() == 40 * 30 * 40
    assert r["M_cube"].cavity.volume() == 40**3
    assert r["M_sphere"].cavity.volume() == pytest.approx(4 / 3 * math.pi * 20**3)
    assert r["M_pyramid"].cavity.volume() == pytest.approx(40 * 40 * 40 / 3)
    assert [x.mass_g for x in r.values()] == [130, 100, 82, 65, 111]
    assert all(c.is_feasible() for c in ALL_REFERENCE)


def test_feasibility_constraints():
    assert Sphere(23.75).is_feasible() and not Sphere(23.9).is_feasible()
    # a centred box 0.05 mm too tall breaks the wall at both faces: two violated constraints
    assert Cuboid(20, 15, 23.8).penalty() == pytest.approx(2 * 25 * 0.05**2)
    apex_out = Pyramid(c=-20, b1=20, b2=20, h=45, axis=1, sign=1)  # apex at y = 25
    assert not apex_out.is_feasible()
    assert apex_out.constraints().max() == pytest.approx(1.25)


def test_iou_self_disjoint_and_partial():
    for c in ALL_REFERENCE[1:]:
        assert iou(c, c) == pytest.approx(1.0, abs=1e-6)  # manifold3d works in float32
    assert iou(Sphere(5, (10, 0, 0)), Sphere(5, (-10, 0, 0))) == 0.0
    # two boxes overlapping by half along x: IoU = 1/3
    assert iou(Cuboid(10, 10, 10, (5, 0, 0)), Cuboid(10, 10, 10, (-5, 0, 0))) == pytest.approx(1 / 3)
    assert iou(NoCavity(), NoCavity()) == 1.0 and iou(NoCavity(), Sphere(5)) == 0.0


def test_surface_distance():
    # points sampled on the faceted spheres lie up to ~0.01·r inside the true surface
    assert surface_distance(Sphere(10), Sphere(12)) == pytest.approx(2.0, abs=5e-3)
    assert surface_distance(Cuboid(10, 10, 10), Cuboid(10, 10, 10)) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("text", [
    "none", "sphere:r=20", "cube:a=40", "cube:a=40,z=36", "cuboid:x=40,y=30,z=40",
    "pyramid:base=40,h=40,offset=-20,apex=+Y", "pyramid:base=40x36,h=30,offset=5,apex=-Z",
    "sphere:r=12.5,cx=3,cz=-1", "ellipsoid:x=40,y=30,z=36", "ellipsoid:x=10,y=44,z=22,cx=2,cy=-1",
])
def test_syntax_round_trip(text):
    assert format_cavity(parse_cavity(text)) == text


def test_cavity_label_rounds_the_lengths_for_a_reader():
    assert cavity_label(Sphere(17.14998080975159)) == "sphere:r=17.1"
    p = Pyramid(c=-13.681002886054902, b1=15.3180, b2=15.3180, h=37.1810028860424, axis=1, sign=1)
    assert cavity_label(p) == "pyramid:base=30.6,h=37.2,offset=-13.7,apex=+Y"
    assert cavity_label(CubeCavity(2e-05, 6.0), 2) == "cube:a=0.00,z=12"  # exponents too; integers stay
    assert parse_cavity(cavity_label(p)) == Pyramid(-13.7, 15.3, 15.3, 37.2, 1, 1)  # still the syntax
    assert cavity_label(Pyramid(c=-0.04, b1=10.0, b2=10.0, h=20.0)) == "pyramid:base=20,h=20,offset=0.0,apex=+Y"


def test_reference_names_and_half_lengths():
    assert parse_cavity("M_cube") == CubeCavity(20.0, 20.0)
    assert parse_cavity("cube:a=40,z=36") == CubeCavity(20.0, 18.0)
    assert parse_cavity("pyramid:base=40x36,h=40,offset=-20,apex=+Y") == Pyramid(-20, 20, 18, 40, 1, 1)
    assert parse_cavity("ellipsoid:x=40,y=30,z=36") == Ellipsoid(20.0, 15.0, 18.0)


@pytest.mark.parametrize("text, fragment", [
    ("blob:r=3", "unknown cavity family"),
    ("sphere:r=-2", "must be positive"),
    ("sphere:r=abc", "not a number"),
    ("sphere:d=3", "unknown key"),
    ("cuboid:x=4,y=3", "missing z"),
    ("pyramid:base=40,h=40,apex=+W", "apex must be"),
    ("sphere:r=2,r=3", "given twice"),
    ("sphere:r=nan", "not finite"),
    ("ellipsoid:x=40,y=30", "missing z"),
    ("ellipsoid:x=40,y=30,z=0", "must be positive"),
    ("none:r=3", "takes no parameters"),
])
def test_syntax_errors_name_the_problem(text, fragment):
    with pytest.raises(CavitySyntaxError, match=fragment):
        parse_cavity(text)


lengths = st.floats(0.5, 40, allow_nan=False).map(lambda v: round(v, 3))


@st.composite
def cavities(draw):
    kind = draw(st.sampled_from(["sphere", "cube", "cuboid", "pyramid", "ellipsoid"]))
    if kind == "sphere":
        return Sphere(draw(lengths) / 2, (draw(st.sampled_from([0.0, 1.5])), 0.0, 0.0))
    if kind == "cube":
        return CubeCavity(draw(lengths) / 2, draw(lengths) / 2)
    if kind == "cuboid":
        return Cuboid(draw(lengths) / 2, draw(lengths) / 2, draw(lengths) / 2)
    if kind == "ellipsoid":
        return Ellipsoid(draw(lengths) / 2, draw(lengths) / 2, draw(lengths) / 2, (0.0, draw(st.sampled_from([0.0, -2.5])), 0.0))
    axis, sign = draw(st.sampled_from(PYRAMID_ORIENTATIONS))
    return Pyramid(draw(st.floats(-20, 20).map(lambda v: round(v, 2))), draw(lengths) / 2, draw(lengths) / 2,
                   draw(lengths), axis, sign)


@settings(max_examples=60, deadline=None)
@given(cavities())
def test_property_round_trip_and_dict(c):
    assert parse_cavity(format_cavity(c)) == c
    assert cavity_from_dict(cavity_to_dict(c)) == c


@settings(max_examples=40, deadline=None)
@given(cavities(), st.lists(st.tuples(*[st.floats(-30, 30)] * 3), min_size=1, max_size=20))
def test_property_sdf_is_one_lipschitz_and_consistent_with_bounds(c, pts):
    p = np.array(pts)
    d = c.sdf(p)
    lo, hi = c.bounds()
    outside_box = np.any((p < lo - 1e-9) | (p > hi + 1e-9), axis=1)
    assert np.all(d[outside_box] > 0)  # outside the bounding box means outside the cavity
    q = p + 0.5
    assert np.all(np.abs(c.sdf(q) - d) <= np.linalg.norm(q - p, axis=1) + 1e-9)

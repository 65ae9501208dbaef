import math

import pytest

from labcore.core.locations import (GRIPPERS, GROUPS, LOCATIONS, LocationError, parse_gripper, parse_group,
                                    parse_location, region_counts)


def test_counts_and_names():
    assert len(GROUPS) == 27 and len(LOCATIONS) == 54
    assert len({g.name for g in GROUPS}) == 27 and len({loc.name for loc in LOCATIONS}) == 54
    assert region_counts() == {"center": 6, "edge": 24, "off": 24}
    for loc in LOCATIONS:
        assert parse_location(loc.name) == loc
    for g in GROUPS:
        assert parse_group(g.name) == g


def test_offsets_and_points():
    g20, g25 = GRIPPERS["G20"], GRIPPERS["G25"]
    assert (g20.edge_offset, g20.off_offset) == (15.0, 7.5)
    assert (g25.edge_offset, g25.off_offset) == (12.5, 6.25)
    assert list(parse_location("+Y:edge:-X").point(g20)) == [-15.0, 25.0, 0.0]
    assert list(parse_location("-Z:off:+Y").point(g20)) == [0.0, 7.5, -25.0]


def test_h_flat_matches_method():
    # h_flat = 2(1-ν²)F/(π E a_c), a_c = s/√π  → 1.29 mm (G20), 1.03 mm (G25)
    assert GRIPPERS["G20"].h_flat() == pytest.approx(2 * (1 - 0.49**2) * 7.5 / (math.pi * 0.25 * 20 / math.sqrt(math.pi)))
    assert round(GRIPPERS["G20"].h_flat(), 2) == 1.29 and round(GRIPPERS["G25"].h_flat(), 2) == 1.03


@pytest.mark.parametrize("name, fragment", [
    ("X:middle", "location type"), ("W:center", "must be X, Y or Z"), ("X:edge", "needs a direction"),
    ("X:center:+Y", "takes no direction"), ("X:off:+X", "must lie in the face"),
])
def test_group_errors(name, fragment):
    with pytest.raises(LocationError, match=fragment):
        parse_group(name)


def test_location_and_gripper_errors():
    with pytest.raises(LocationError, match="face sign"):
        parse_location("X:center")
    with pytest.raises(LocationError, match="unknown gripper"):
        parse_gripper("G30")


def test_any_spelling_parses_to_the_one_canonical_name():
    assert parse_location(" +x:CENTER ").name == "+X:center"
    assert parse_location("-z:Off:+y").name == "-Z:off:+Y"
    assert parse_group("y:edge:-x").name == "Y:edge:-X"
    assert parse_gripper(" g25 ").name == "G25"
    with pytest.raises(LocationError, match="face sign"):
        parse_location("x:center")

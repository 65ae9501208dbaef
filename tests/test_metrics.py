import math

import pytest

from labcore.core.geometry import Cuboid, NoCavity, Pyramid, Sphere
from labcore.core.metrics import compare


def test_metrics_by_hand():
    m = compare(Cuboid(21.0, 15.0, 19.0), Cuboid(20.0, 15.0, 20.0))
    # full dimensions 42,30,38 vs 40,30,40 and the origin (0,0,0): errors 2,0,2,0,0,0
    assert m["abs_mm"] == {"x": 2.0, "y": 0.0, "z": 2.0, "cx": 0.0, "cy": 0.0, "cz": 0.0}
    assert m["pct"]["x"] == pytest.approx(5.0) and m["pct"]["cx"] is None
    assert m["rmse_mm"] == pytest.approx(math.sqrt(8 / 6))
    assert m["sre_pct"] == pytest.approx(math.sqrt(8 / 6) / 48000 ** (1 / 3) * 100)
    assert m["volume_error_mm3"] == pytest.approx(42 * 30 * 38 - 48000)
    assert 0 < m["iou"] < 1 and m["family_correct"]


def test_wrong_family_gets_only_geometric_metrics():
    m = compare(Sphere(20.0), Cuboid(20.0, 15.0, 20.0))
    assert not m["family_correct"] and "rmse_mm" not in m and 0 < m["iou"] < 1
    p = compare(Pyramid(-20, 20, 20, 40, 1, -1), Pyramid(-20, 20, 20, 40, 1, 1))
    assert "rmse_mm" not in p  # an upside-down pyramid has no per-dimension comparison
    assert compare(NoCavity(), NoCavity())["iou"] == 1.0

"""Error metrics of an estimate against ground truth (method.md §8)."""

from __future__ import annotations

import math

import numpy as np

from .geometry import Cavity, iou, surface_distance


def dimension_vector(cavity: Cavity) -> np.ndarray:
    """Full dimensions plus the cavity origin [choice, method.md §8], mm (per family:
    ``Cavity.dimension_vector``; the pyramid gives both base sides, height and base centre)."""
    return cavity.dimension_vector()


def dimension_names(cavity: Cavity) -> list[str]:
    return cavity.dimension_names()


def compare(estimate: Cavity, truth: Cavity, meshes: bool = True) -> dict:
    """ABS and % error per dimension, RMSE, volume error, SRE, IoU and surface distance.

    Per-dimension errors need the same family (and, for a pyramid, orientation); otherwise
    only the geometric metrics are given. ``meshes=False`` leaves out the two metrics made on
    meshes (IoU, surface distance: trimesh and manifold3d, ~0.3 s to import, and the meshing),
    for a table on the terminal, which shows neither."""
    out: dict = {
        "family_correct": estimate.family == truth.family,
        "volume_true_mm3": truth.volume(),
        "volume_estimate_mm3": estimate.volume(),
        "volume_error_mm3": estimate.volume() - truth.volume(),
        "volume_error_pct": (100 * (estimate.volume() - truth.volume()) / truth.volume()) if truth.volume() else None,
    }
    if meshes:
        out["iou"] = iou(estimate, truth)
        out["surface_distance_mm"] = surface_distance(estimate, truth)
    same_shape = truth.same_shape_kind(estimate)
    if same_shape:
        e, t = dimension_vector(estimate), dimension_vector(truth)
        names = dimension_names(truth)
        err = e - t
        rmse = float(np.sqrt(np.mean(err**2)))
        out["abs_mm"] = {n: float(abs(v)) for n, v in zip(names, err)}
        out["pct"] = {n: (float(100 * abs(v) / abs(tv)) if tv != 0 else None) for n, v, tv in zip(names, err, t)}
        out["rmse_mm"] = rmse
        out["sre_pct"] = rmse / truth.volume() ** (1 / 3) * 100
    return out


def rmse(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return math.sqrt(float(np.mean((a - b) ** 2)))

"""What ``import labcore`` offers a script for whole measurement tables: stage 2 and 3 with
the default model choice (``model="auto"``, as the CLI), any registered model by name.

    import labcore
    estimates = labcore.estimate()                        # the built-in G20 example, model auto
    estimates = labcore.estimate("readings.csv", "samples.csv", model="influence")
    corrections = labcore.correct_samples(estimates, simulator)

``labcore.estimate`` returns one estimate per (sample, gripper) of the table; each says its
model (``.model``) and why that one (``.model_reason``). The stage-level functions of one
sample stay where they are (``labcore.stages.estimation.estimate``: the influence model on a list of
observations; ``labcore.correct``: its scale correction of one cavity).
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from ..core.data import load_samples
from ..stages.estimation import estimate as estimate_influence  # noqa: F401  (labcore.estimate_influence: one sample)
from ..models import DEFAULT_MODEL
from ..models.base import BUILTIN
from .session import correct_samples, estimate_samples, load_inputs

__all__ = ["correct_samples", "estimate", "estimate_influence"]


def estimate(measurements: pd.DataFrame | str | Path | None = None, samples: dict | str | Path | None = None, *,
             model: str = DEFAULT_MODEL, calibration=BUILTIN, surrogate: str | None = None, settings=None,
             physics_settings=None, baseline_sample: str | None = None, progress=None) -> list:
    """Stage 2 on a measurement table: a DataFrame (``labcore.load_measurements``), a CSV or
    Parquet file, or None for the built-in example (with its reference samples); a DataFrame
    is one ``load_measurements`` read (validated), or rows of one. ``samples``:
    sample → ``SampleInfo`` or a sample table file (masses, true cavities). ``model``: 'auto'
    (the default: the calibrated physics model where a surrogate table and a calibration cover
    the data, else the paper's influence model) or a registered model's name. The other
    options are ``labcore.workflow.session.estimate_samples``'s."""
    table = isinstance(samples, (str, Path))
    if isinstance(measurements, pd.DataFrame):  # read by load_measurements (validated), or a part of one
        df, info = measurements, load_samples(samples) if table else (samples or {})
    else:
        df, info = load_inputs(measurements, samples if table else None)
        info = samples if isinstance(samples, dict) else info
    return estimate_samples(df, info, settings, baseline_sample, progress, model=model, calibration=calibration,
                            surrogate=surrogate, physics_settings=physics_settings)

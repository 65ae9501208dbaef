"""The "unexplained" outcome of stage 2 (issue 22 item 3; issue 20 item 1 is to reuse it): the
readings fail a test of the calibrated model at a stated level, so no family is named. The
table and the JSON ``family`` then read ``unexplained``, beside the closest family (the one
the BIC picked) with its probability, the jaws that fail and by how much.

Kinds of failure (``Unexplained.kind``):

- ``stiffer``: the readings are shallower than the solid cube reads on this calibrated bench,
  beyond its noise; no cavity makes a cube stiffer, so no family can produce them.
- ``softer``: deeper than the deepest reading any cavity of the surrogate table produces,
  beyond the noise: the table holds no cavity that soft.
- ``misfit``: the family the BIC names fits worse than the calibrated noise, model error and
  table error allow: the χ² of its standardised residuals (``FitTest``) lies beyond its
  (1 − level) point. The BIC only ranks the families against each other; this test asks
  whether the best of them explains the readings at all.

Nothing here fits or prints: ``physics_estimation.reachable_range_test`` and
``physics_estimation.misfit_test`` build them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from scipy.special import chdtrc, ndtri

UNEXPLAINED = "unexplained"
KINDS = ("stiffer", "softer", "misfit")


@dataclass(frozen=True)
class Unexplained:
    """Why no family is named: the test that failed, at what level, on which jaws."""

    kind: str  # one of KINDS
    closest: str  # the family the BIC would name
    closest_probability: float
    level: float  # the test's false-alarm probability when the model holds (one-sided)
    statistic: float  # the test's z (how many standard deviations beyond the reachable bound)
    #: location -> relative excess of the reading beyond the reachable bound (negative: shallower)
    jaws: dict[str, float] = field(default_factory=dict)
    note: str = ""

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"unknown kind {self.kind!r}: one of {', '.join(KINDS)}")

    def summary(self) -> dict:
        return {"kind": self.kind, "closest_family": self.closest, "closest_probability": self.closest_probability,
                "level": self.level, "z": self.statistic, "jaws": self.jaws, "note": self.note}


@dataclass(frozen=True)
class FitTest:
    """The absolute test of one fit: χ² of its standardised residuals on ν degrees of
    freedom, its p-value (the chance of a χ² this large when the model holds) and the level
    it is judged at; ``jaws``: each jaw's relative residual and standardised residual."""

    chi2: float
    dof: int
    level: float
    sigma_rel: float  # the per-jaw σ the residuals were standardised by
    jaws: dict[str, tuple[float, float]] = field(default_factory=dict)  # location -> (relative, z)

    @property
    def p_value(self) -> float:
        return float(chdtrc(self.dof, self.chi2))

    @property
    def fails(self) -> bool:
        return self.p_value < self.level

    @property
    def z(self) -> float:
        """The p-value as a one-sided normal deviate (how far beyond the model, in σ)."""
        return float(-ndtri(max(self.p_value, 1e-300)))

    def failing_jaws(self) -> dict[str, float]:
        """The jaws beyond the two-sided (1 − level) point of one standardised residual, or,
        when the misfit is spread over all of them, the worst one: relative residual."""
        z_jaw = float(-ndtri(self.level / 2.0))
        out = {k: rel for k, (rel, z) in self.jaws.items() if abs(z) > z_jaw}
        if not out and self.jaws:
            worst = max(self.jaws, key=lambda k: abs(self.jaws[k][1]))
            out = {worst: self.jaws[worst][0]}
        return out

    def summary(self) -> dict:
        return {"chi2": self.chi2, "dof": self.dof, "p": self.p_value, "level": self.level,
                "sigma_rel": self.sigma_rel, "fails": self.fails,
                "jaws": {k: {"rel": rel, "z": z} for k, (rel, z) in self.jaws.items()}}

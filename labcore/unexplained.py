"""The "unexplained" outcome of stage 2 (issue 22 item 3; issue 20 item 1 is to reuse it): the
readings fail a test of the calibrated model at a stated level, so no family is named. The
table and the JSON ``family`` then read ``unexplained``, beside the closest family (the one
the BIC picked) with its probability, the jaws that fail and by how much.

Kinds of failure (``Unexplained.kind``):

- ``stiffer``: the readings are shallower than the solid cube reads on this calibrated bench,
  beyond its noise; no cavity makes a cube stiffer, so no family can produce them.
- ``softer``: deeper than the deepest reading any cavity of the surrogate table produces,
  beyond the noise: the table holds no cavity that soft.
- (issue 20 item 1, to come: ``misfit``, the best family's fit fails an absolute test.)

Nothing here fits or prints: ``physics_estimation.reachable_range_test`` builds one.
"""

from __future__ import annotations

from dataclasses import dataclass, field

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

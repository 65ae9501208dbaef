"""Ties broken by a stated rule, never by floating-point noise.

Two fits that are the same model of the same data (a symmetric cavity in its six pyramid
orientations, two families that both reach the noise floor) get BICs that differ in the last
bits, by an amount that depends on the CPU's summation order. Ranking on the raw floats would
then order them differently from one machine to the next, and so would every output a user
sees. The rule: BICs are compared rounded to ``BIC_DECIMALS`` decimals (a BIC difference of
1e-6 is a likelihood ratio of 1 + 5e-7, far below anything the data can tell), and equal
rounded BICs go to the earlier item in a fixed order: the simpler family first (the order of
``labcore.core.cavities.FAMILIES``), the pyramid's orientations in the order +X, −X, +Y, −Y, +Z, −Z.
Stage 1's equal-margin sets follow the same idea (``labcore.stages.selection``: margins to ~12
significant digits, then the groups' order).
"""

from __future__ import annotations

BIC_DECIMALS = 6
#: the pyramid's orientations in their tie-breaking order (that of ``PYRAMID_ORIENTATIONS``)
ORIENTATION_ORDER = ("+X", "-X", "+Y", "-Y", "+Z", "-Z")


def bic_key(bic: float, rank: int = 0) -> tuple[float, int]:
    """Sort key: the BIC rounded to ``BIC_DECIMALS``, then ``rank`` (the fixed order) on a tie."""
    return round(float(bic), BIC_DECIMALS), rank


def orientation_rank(orientation: str) -> int:
    """Where an orientation ('+Y') stands in the tie-breaking order."""
    return ORIENTATION_ORDER.index(orientation) if orientation in ORIENTATION_ORDER else len(ORIENTATION_ORDER)

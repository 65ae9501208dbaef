"""The cavity volume a weighed mass implies, and its uncertainty from stated physical sources
(method.md §7). One place for both stage-2 models: the influence model's mass residual
(``labcore.stages.estimation``) and the physics model's (``labcore.stages.physics_estimation``).

    V = L³ − m/ρ,   σ_V² = (δρ · m/ρ)² + (q/√12 / ρ)²

- δρ, the density's relative uncertainty, ±2 %: method.md takes ρ = 1.05 g/cm³ for Dragon Skin
  10, Smooth-On's technical bulletin gives a specific gravity of 1.07 (1.9 % apart), and a cast
  part's density also moves with its mix ratio and trapped air. The error of ρ scales the
  silicone's volume m/ρ, not L³: a light cube (a large cavity) is known better in absolute
  terms than a heavy one.
- q, the scale's resolution: the masses are given in whole grams (method.md §2), a rounding
  error uniform over ±q/2 (standard deviation q/√12).

Nothing here is fitted to the example: on it σ_V/L³ comes out 1.0 % (M_cube, 65 g) to 2.0 %
(M_full, 130 g).
"""

from __future__ import annotations

import math

from .cavities import SIDE
from .locations import DENSITY_G_PER_MM3

#: relative uncertainty of the silicone's density (method.md's 1.05 against the maker's 1.07)
DENSITY_RTOL = 0.02
#: the weighing's resolution, g (the masses are whole grams)
SCALE_RESOLUTION_G = 1.0
#: [rule, issue 20 item 2] a weighed mass whose implied void lies this many standard
#: deviations above zero rules out the solid cube ('none' is then not named by either model)
NONE_RULED_OUT_Z = 5.0


def cavity_volume_mm3(mass_g: float, density_g_mm3: float = DENSITY_G_PER_MM3) -> float:
    """Cavity volume implied by the weighed mass: V = L³ − m/ρ (method.md §7)."""
    return SIDE**3 - mass_g / density_g_mm3


def volume_sigma_mm3(mass_g: float, density_g_mm3: float = DENSITY_G_PER_MM3, density_rtol: float = DENSITY_RTOL,
                     resolution_g: float = SCALE_RESOLUTION_G) -> float:
    """Standard uncertainty of ``cavity_volume_mm3(mass_g)`` from the density's and the
    scale's uncertainties (independent, added in quadrature)."""
    material_mm3 = mass_g / density_g_mm3
    return math.hypot(density_rtol * material_mm3, resolution_g / math.sqrt(12.0) / density_g_mm3)


def volume_sigma(target_volume_mm3: float | None, volume_noise: float | None,
                 density_g_mm3: float = DENSITY_G_PER_MM3) -> float:
    """σ of a mass-derived cavity volume as both stage-2 models use it: from the density and
    the scale (``volume_sigma_mm3`` of the mass that volume implies), or the fixed fraction
    ``volume_noise`` of L³ when a caller sets one; NaN without a volume (no mass residual)."""
    if volume_noise is not None:
        return volume_noise * SIDE**3
    if target_volume_mm3 is None:
        return math.nan
    return volume_sigma_mm3(density_g_mm3 * (SIDE**3 - target_volume_mm3), density_g_mm3)


def void_z(target_volume_mm3: float | None, sigma_mm3: float | None) -> float | None:
    """How many standard deviations the mass-implied void lies above zero (None: no mass)."""
    if target_volume_mm3 is None or sigma_mm3 is None or not sigma_mm3 > 0:
        return None
    return float(target_volume_mm3 / sigma_mm3)


def rules_out_none(target_volume_mm3: float | None, sigma_mm3: float | None) -> bool:
    """Whether the weighing alone excludes the solid cube (``NONE_RULED_OUT_Z``)."""
    z = void_z(target_volume_mm3, sigma_mm3)
    return z is not None and z >= NONE_RULED_OUT_Z

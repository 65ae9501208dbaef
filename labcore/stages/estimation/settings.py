"""Stage 2's inputs and outputs: the settings (method.md §5/§10 and our options), an
observation (depth over baseline), a family fit and the result of ``estimate``."""

from __future__ import annotations

from dataclasses import dataclass, field

from ...core.cavities import FAMILIES, PAPER_FAMILIES, W_MIN, Cavity
from ...core.locations import DENSITY_G_PER_MM3, E_DEFAULT, NU_DEFAULT, Gripper, Location
from ...core.ties import bic_key
from ...core.weighing import cavity_volume_mm3


#: The families stage 2 fits by default: the paper's five (others, such as the ellipsoid,
#: are added with EstimationSettings.families or the CLI's --families).
FAMILY_ORDER = PAPER_FAMILIES


@dataclass(frozen=True)
class EstimationSettings:
    """Hyperparameters of method.md §5/§10 and our options."""

    lambda_b: float = 3.0  # spatial decay (mm)
    delta_e: float = 0.15  # Huber threshold
    omega_point: float = 0.30  # ω_i
    omega_cap: float = 3.0  # cap of ω_ij
    sigma_anti: float = 0.12  # antisymmetry scale of ω_ij
    beta: float = 25.0  # infeasibility penalty
    w_min: float = W_MIN
    # [choice] RSS floor that guards log(0): a fit is not better than the noise of a median
    # ratio (≈ 0.08 mm spread / √10 repetitions / 1.3 mm baseline ≈ 0.02–0.03).
    ratio_noise: float = 0.025
    # [ours] jaw-footprint sampling: 1 = the jaw centre (the paper), n = an n×n grid on the jaw
    footprint: int = 3
    # [ours] mass residual. volume_noise None: the volume's uncertainty from its physical
    # sources, the density (±2 %) and the scale (labcore.core.weighing.volume_sigma_mm3: 1.0–2.0 % of
    # L³ on the example); a number: a fixed fraction of L³ (the earlier 0.01 was chosen on the
    # example, where M_cube turns into a sphere at 0.02)
    use_mass: bool = True
    volume_noise: float | None = None
    density_g_mm3: float = DENSITY_G_PER_MM3
    families: tuple[str, ...] = FAMILY_ORDER
    max_nfev: int = 400  # per start
    # [ours] "batched": our Levenberg–Marquardt on all starts and variants of a family at once;
    # "scipy": least_squares per start (the paper's solver), kept for comparison
    solver: str = "batched"
    # [ours] pyramid orientations whose BIC lies within this of the best are a tie, reported as
    # one (both orientations and their BIC): ΔBIC < 2 is "not worth more than a bare mention"
    # (Kass & Raftery 1995), and the influence model treats a flat base and a pointed apex alike
    orientation_tie_bic: float = 2.0
    # [ours, off] break such a tie by putting the pyramid's base toward the softer jaw. The rule
    # was read off M_pyramid's own ratios (1.32 over the base, 0.82 over the apex), so it is not
    # in the default path; the BIC's own order decides, and the tie is reported
    orientation_rule: bool = False

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class Observation:
    """One jaw: its location, median depth, homogeneous baseline depth and their ratio."""

    location: Location
    depth_mm: float
    baseline_mm: float

    @property
    def ratio(self) -> float:
        return self.depth_mm / self.baseline_mm


@dataclass
class FamilyFit:
    family: str
    cavity: Cavity
    psi: float
    energy: float
    energy_history: list[float]
    rss: float
    bic: float
    n: int
    q: int
    penalty: float
    huber_weights: dict[str, float]
    predicted: dict[str, float]
    volume_mm3: float
    success: bool = True
    message: str = ""

    def summary(self) -> dict:
        return {
            "family": self.family,
            "cavity": str(self.cavity),
            "psi": self.psi,
            "energy": self.energy,
            "rss": self.rss,
            "bic": self.bic,
            "q": self.q,
            "penalty": self.penalty,
        }


@dataclass
class EstimationResult:
    observations: list[Observation]
    fits: dict[str, FamilyFit]  # best fit per family (the pyramid: its best orientation)
    pyramid_fits: dict[str, FamilyFit] = field(default_factory=dict)  # per orientation, '+Y' …
    mass_volume_mm3: float | None = None
    orientation_tie: list[str] = field(default_factory=list)  # tied pyramid orientations, if any
    #: the weighed mass puts the void NONE_RULED_OUT_Z σ above zero: 'none' is not named
    none_ruled_out: bool = False

    @property
    def best(self) -> FamilyFit:
        order = list(FAMILIES)  # ties go to the simpler, earlier family (labcore.core.ties)
        allowed = [f for f in self.fits.values() if not (self.none_ruled_out and f.family == "none")]
        return min(allowed or self.fits.values(), key=lambda f: bic_key(f.bic, order.index(f.family)))

    def bic_by_family(self) -> dict[str, float]:
        return {k: f.bic for k, f in self.fits.items()}


# -- observations ------------------------------------------------------------------------
def make_observations(depths: dict[Location, float], baseline: dict[Location, float]) -> list[Observation]:
    """Pair every measured jaw with its baseline depth (error if one is missing or not > 0)."""
    obs = []
    for loc in sorted(depths):
        if loc not in baseline:
            raise ValueError(f"no homogeneous baseline depth for {loc.name}: give a baseline for every measured location")
        if not baseline[loc] > 0:
            raise ValueError(f"baseline depth for {loc.name} must be positive, got {baseline[loc]}")
        obs.append(Observation(loc, float(depths[loc]), float(baseline[loc])))
    if not obs:
        raise ValueError("no measurements to estimate from")
    return obs


def analytic_baseline(locations, gripper: Gripper, e_mpa: float = E_DEFAULT, nu: float = NU_DEFAULT) -> dict[Location, float]:
    """h_flat at the face centres (method.md §5); other locations need an FEM or measured baseline."""
    out = {}
    for loc in locations:
        if loc.kind != "center":
            raise ValueError(
                f"{loc.name} is not a face centre: the analytic h_flat baseline holds only at face centres; "
                "give a measured homogeneous sample (calibration) or an FEM baseline for the other locations"
            )
        out[loc] = gripper.h_flat(e_mpa, nu)
    return out


def mass_volume(mass_g: float, density_g_mm3: float = DENSITY_G_PER_MM3) -> float:
    """Cavity volume implied by the weighed mass: V = L³ − m/ρ (method.md §7)."""
    return cavity_volume_mm3(mass_g, density_g_mm3)

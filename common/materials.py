"""Contact materials the pen can press on (§III-C of the paper: hard silicon, soft silicon, sponge).

The pen ends in a ball of radius R = 5 mm (`PEN_TIP_RADIUS_M`, the collision sphere of the URDF's tool), so
every contact is a sphere pressed into a flat, thick, soft half-space. The elastic part is Hertz's,
F = (4/3) E* √R δ^1.5 with E* = E / (1 − ν²): the force grows as δ^1.5 because the contact circle grows
with the depth, for every material alike. The paper gives no figures, so E and ν are order-of-magnitude
estimates (force at the reference depth δ_ref = 2 mm in brackets):

- hard silicon: Shore ~40A, E ≈ 1.5 MPa, ν ≈ 0.5   → (4/3) E* √R ≈ 1.9e5 N/m^1.5 (17 N at 2 mm)
- soft silicon: Shore ~10A, E ≈ 0.375 MPa, ν ≈ 0.5 → ≈ 4.7e4 N/m^1.5 (4.2 N at 2 mm, the default task)
- sponge: open-cell foam, E ≈ 0.1 MPa, ν ≈ 0.3     → ≈ 1.0e4 N/m^1.5 (0.93 N at 2 mm)

Hertz assumes small indentations (δ ≪ R) of a continuum. At 0.5–3.5 mm under a 5 mm ball that is an
extrapolation for every material, and a foam's cells buckle beyond a few per cent of local strain (a stress
plateau, Gibson & Ashby) that would flatten its curve: the law is a stated first approximation, the same
form for all three, not a model of foam micro-mechanics.

Losses: the Hunt–Crossley law (Hunt & Crossley 1975), a law commonly used for soft contacts in haptics and
contact identification (e.g. Diolaiti et al. 2005, Haddadi & Hashtrudi-Zaad 2012, who identify n per
object; here n = 1.5 is fixed beforehand by the geometry), F = k_hc δⁿ + λ δⁿ δ̇: the damping grows with the
contact like the stiffness does, so force and damping vanish together at first touch (no jump), and the
loading–unloading loop closes at the origin. (A Kelvin–Voigt element F = k δ + c δ̇ jumps to c δ̇ at touch
and would pull at separation were the solver's force not clipped at zero.) λ is set by a relaxation time
τ = c / k at δ_ref, where Kelvin–Voigt's loss factor would be tan δ = 2π f τ: silicone rubbers recover in
a few milliseconds (τ ≈ 5 ms hard, 20 ms soft: tan δ ≈ 0.03 and 0.13 at 1 Hz), an open-cell polyurethane
sponge more slowly (τ = 0.1 s: tan δ ≈ 0.6 at 1 Hz, at the lossy end of what such foams show). Under
Hunt–Crossley the effective τ is τ · δ / δ_ref (0.025 s at 0.5 mm, 0.175 s at 3.5 mm for the sponge), and
the unloading force stays positive only while the pen withdraws slower than δ_ref / τ (0.4, 0.1 and
0.02 m/s). Friction is the pen's coefficient on each surface (silicone is grippy, foam less so).

The simulator is PyBullet's soft contact (contactStiffness / contactDamping: a linear spring–damper on the
penetration). Before every physics step the slave gives it the law's secant coefficients at the pen's
indentation (`contact_coefficients`): K(δ) = k_hc δ^(n−1), D(δ) = λ δⁿ, so that K δ + D δ̇ is the law.
The indentation is the contact point's, extrapolated two physics steps ahead (the contact point is one step
old, and the solver's implicit step looks one further): within 1 % of the law in a 0.5 s press and lift.

The two silicones' damping at 2 mm coincides (42 N·s/m: τ · k is the same product for both); their
relaxation times, and so their loss factors, differ fourfold.

Until 2026-12-15 all three were Kelvin–Voigt elements with a flat-punch stiffness (k = 2 a E / (1 − ν²),
a = 2.5 mm), which matched neither the pen's ball tip nor a foam, and made a spring–damper per material
the simulator's own law; an interim step made only the sponge Hunt–Crossley (DESIGN.md §3 has both).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

PEN_TIP_RADIUS_M = 0.005
"""R: radius of the pen's ball tip (the URDF's collision sphere; a test holds them equal)."""
HERTZ_EXPONENT = 1.5
"""n of a sphere on an elastic half-space (Hertz)."""
REFERENCE_DEPTH_M = 0.002
"""δ_ref: the indentation at which a Hunt–Crossley material's stiffness and damping are `stiffness_n_m` and
`damping_n_s_m`."""
CONTACT_LAW_VERSION = 2
"""Bumped whenever the simulated contact changes (part of the force trials' cache key)."""
MIN_CONTACT_DEPTH_M = 5e-5
"""Indentation floor for the secant coefficients: at δ → 0 a Hunt–Crossley contact's K and D vanish, and
PyBullet's soft contact needs K·dt + D > 0."""


@dataclass(frozen=True)
class Material:
    """A surface as the simulated contact sees it: a normal contact law plus Coulomb friction."""

    name: str
    stiffness_n_m: float
    """Normal contact stiffness, N/m (force per metre of indentation); at `REFERENCE_DEPTH_M` for a
    Hunt–Crossley material."""
    damping_n_s_m: float
    """Normal contact damping, N·s/m; at `REFERENCE_DEPTH_M` for a Hunt–Crossley material."""
    lateral_friction: float
    """Coulomb friction coefficient between the pen and the surface (dimensionless)."""
    hunt_crossley_exponent: float | None = None
    """n of the Hunt–Crossley law F = k_hc δⁿ + λ δⁿ δ̇; None for a Kelvin–Voigt element F = k δ + c δ̇."""

    def __post_init__(self) -> None:
        for field_name in ("stiffness_n_m", "damping_n_s_m", "lateral_friction"):
            value = getattr(self, field_name)
            if not value >= 0.0:  # also rejects NaN
                raise ValueError(f"{field_name} must be >= 0, got {value!r}")
        n = self.hunt_crossley_exponent
        if n is not None and not 1.0 <= n <= 3.0:
            raise ValueError(f"hunt_crossley_exponent must lie in [1, 3] or be None, got {n!r}")

    def contact_coefficients(self, depth_m: float) -> tuple[float, float]:
        """(K, D): the contact stiffness (N/m) and damping (N·s/m) to give the simulator at indentation
        `depth_m`, so that K δ + D δ̇ is this material's law (constant for Kelvin–Voigt; the secant of the
        Hunt–Crossley law otherwise, with δ floored at `MIN_CONTACT_DEPTH_M`)."""
        n = self.hunt_crossley_exponent
        if n is None:
            return self.stiffness_n_m, self.damping_n_s_m
        r = max(depth_m, MIN_CONTACT_DEPTH_M) / REFERENCE_DEPTH_M
        return self.stiffness_n_m * r ** (n - 1.0), self.damping_n_s_m * r**n

    def normal_force_n(self, depth_m: float, rate_m_s: float) -> float:
        """The law's normal force at indentation δ = `depth_m` (> 0 pressing in) and rate δ̇ = `rate_m_s`
        (> 0 pressing further), clipped at zero (a surface only pushes); 0 out of contact."""
        if depth_m <= 0.0:
            return 0.0
        n = self.hunt_crossley_exponent
        if n is None:
            return max(0.0, self.stiffness_n_m * depth_m + self.damping_n_s_m * rate_m_s)
        r = (depth_m / REFERENCE_DEPTH_M) ** n
        return max(0.0, r * (self.stiffness_n_m * REFERENCE_DEPTH_M + self.damping_n_s_m * rate_m_s))

    @property
    def has_surface(self) -> bool:
        """False for `none`: no surface is placed at all."""
        return self.name != "none"


def hertz_material(
    name: str,
    youngs_modulus_pa: float,
    poisson_ratio: float,
    relaxation_time_s: float,
    lateral_friction: float,
) -> Material:
    """A Hunt–Crossley material for the pen's ball tip: k_hc = (4/3) E* √R (Hertz), given as its secant
    stiffness at δ_ref, and damping τ times that stiffness at δ_ref (module docstring)."""
    e_star_pa = youngs_modulus_pa / (1.0 - poisson_ratio**2)
    k_hc = 4.0 / 3.0 * e_star_pa * math.sqrt(PEN_TIP_RADIUS_M)  # N/m^1.5
    k_ref = k_hc * REFERENCE_DEPTH_M ** (HERTZ_EXPONENT - 1.0)  # secant: F(δ_ref) / δ_ref
    return Material(
        name,
        stiffness_n_m=k_ref,
        damping_n_s_m=relaxation_time_s * k_ref,
        lateral_friction=lateral_friction,
        hunt_crossley_exponent=HERTZ_EXPONENT,
    )


MATERIALS: dict[str, Material] = {
    "hard_silicon": hertz_material("hard_silicon", 1.5e6, 0.5, relaxation_time_s=0.005, lateral_friction=0.8),
    "soft_silicon": hertz_material(
        "soft_silicon", 0.375e6, 0.5, relaxation_time_s=0.02, lateral_friction=1.0
    ),
    "sponge": hertz_material("sponge", 0.1e6, 0.3, relaxation_time_s=0.1, lateral_friction=0.6),
    "none": Material("none", stiffness_n_m=0.0, damping_n_s_m=0.0, lateral_friction=0.0),
}
"""Every material a scenario may name; `none` means no surface (free air)."""


def get_material(name: str) -> Material:
    """The material called `name`; ValueError naming the valid ones otherwise."""
    try:
        return MATERIALS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown material {name!r}; valid: {', '.join(sorted(MATERIALS))}") from None

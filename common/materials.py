"""Contact materials the pen can press on (§III-C of the paper: hard silicon, soft silicon, sponge).

The paper gives no stiffness figures, so ours are order-of-magnitude estimates for a flat pen tip of radius
a = 2.5 mm pressed into an elastic half-space, k = 2 a E / (1 − ν²) (Boussinesq flat punch):

- hard silicon: Shore ~40A, E ≈ 1.5 MPa, ν ≈ 0.5  → k ≈ 1.0e4 N/m (20 N at 2 mm)
- soft silicon: Shore ~10A, E ≈ 0.375 MPa, ν ≈ 0.5 → k ≈ 2.5e3 N/m (5 N at 2 mm, the default task)
- sponge: open-cell foam, E ≈ 0.1 MPa, ν ≈ 0.3    → k ≈ 5.5e2 N/m (~1 N at 2 mm)

Damping is set by a relaxation time τ = c / k of a Kelvin–Voigt element, whose loss factor at frequency f is
tan δ = 2π f τ: silicone rubbers recover in a few milliseconds (τ ≈ 5 ms hard, 20 ms soft: tan δ ≈ 0.03 and
0.13 at 1 Hz), an open-cell polyurethane sponge more slowly (τ = 0.1 s: tan δ ≈ 0.6 at 1 Hz, at the lossy end
of what such foams show), so the sponge is by far the most damped, relative to its stiffness and in absolute
terms. (An earlier τ = 0.2 s meant tan δ ≈ 1.3 at 1 Hz, more than foams show.)
Friction is the pen's coefficient on each surface (silicone is grippy, foam less so).

Contact laws. Silicone under a flat punch is close to linear elastic at these depths (Boussinesq), so both
silicones are Kelvin–Voigt elements, F = k δ + c δ̇. An open-cell foam is not: its cells bend and buckle, so
its force grows faster than linearly with the indentation of a punch and its losses grow with the crushed
volume. The law used for such soft contacts in haptics and contact identification is Hunt–Crossley (Hunt &
Crossley 1975; identified online e.g. by Diolaiti et al. 2005 and Haddadi & Hashtrudi-Zaad 2012),
F = k_hc δⁿ + λ δⁿ δ̇, here with n = 1.5. Unlike Kelvin–Voigt, its force and damping vanish together at first
touch and at separation (no jump, no pull), and loading and unloading form a hysteresis loop. The sponge's
k_hc and λ are set so that at the reference depth δ_ref = 2 mm its force per indentation (secant stiffness)
and its damping are the estimates above: k_hc = k δ_ref^(1−n), λ = c δ_ref^(−n) (the same 1.1 N at 2 mm as
before; 0.14 N at 0.5 mm instead of 0.28 N, 2.5 N at 3.5 mm instead of 1.9 N). Until 2026-12-15 the sponge
was Kelvin–Voigt as well, and a spring–damper per material was then the simulator's own law for all three.

The simulator is PyBullet's soft contact (contactStiffness / contactDamping, a spring–damper on the
penetration). A Hunt–Crossley material is fed its secant coefficients at the current indentation before
every physics step (`contact_coefficients`): K(δ) = k_hc δ^(n−1), D(δ) = λ δⁿ, so K δ + D δ̇ is the law
above, with the indentation one physics step (2.5 ms) old.
"""

from __future__ import annotations

from dataclasses import dataclass

REFERENCE_DEPTH_M = 0.002
"""δ_ref: the indentation at which a Hunt–Crossley material's stiffness and damping are `stiffness_n_m` and
`damping_n_s_m`."""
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


MATERIALS: dict[str, Material] = {
    "hard_silicon": Material("hard_silicon", stiffness_n_m=1.0e4, damping_n_s_m=50.0, lateral_friction=0.8),
    "soft_silicon": Material("soft_silicon", stiffness_n_m=2.5e3, damping_n_s_m=50.0, lateral_friction=1.0),
    "sponge": Material(
        "sponge", stiffness_n_m=5.5e2, damping_n_s_m=55.0, lateral_friction=0.6, hunt_crossley_exponent=1.5
    ),
    "none": Material("none", stiffness_n_m=0.0, damping_n_s_m=0.0, lateral_friction=0.0),
}
"""Every material a scenario may name; `none` means no surface (free air)."""


def get_material(name: str) -> Material:
    """The material called `name`; ValueError naming the valid ones otherwise."""
    try:
        return MATERIALS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown material {name!r}; valid: {', '.join(sorted(MATERIALS))}") from None

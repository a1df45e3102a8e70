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
The values are fed to the simulator as a contact spring–damper (PyBullet's contactStiffness/contactDamping).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Material:
    """A surface as the simulated contact sees it: a normal spring–damper plus Coulomb friction."""

    name: str
    stiffness_n_m: float
    """Normal contact stiffness, N/m (force per metre of indentation)."""
    damping_n_s_m: float
    """Normal contact damping, N·s/m."""
    lateral_friction: float
    """Coulomb friction coefficient between the pen and the surface (dimensionless)."""

    def __post_init__(self) -> None:
        for field_name in ("stiffness_n_m", "damping_n_s_m", "lateral_friction"):
            value = getattr(self, field_name)
            if not value >= 0.0:  # also rejects NaN
                raise ValueError(f"{field_name} must be >= 0, got {value!r}")

    @property
    def has_surface(self) -> bool:
        """False for `none`: no surface is placed at all."""
        return self.name != "none"


MATERIALS: dict[str, Material] = {
    "hard_silicon": Material("hard_silicon", stiffness_n_m=1.0e4, damping_n_s_m=50.0, lateral_friction=0.8),
    "soft_silicon": Material("soft_silicon", stiffness_n_m=2.5e3, damping_n_s_m=50.0, lateral_friction=1.0),
    "sponge": Material("sponge", stiffness_n_m=5.5e2, damping_n_s_m=55.0, lateral_friction=0.6),
    "none": Material("none", stiffness_n_m=0.0, damping_n_s_m=0.0, lateral_friction=0.0),
}
"""Every material a scenario may name; `none` means no surface (free air)."""


def get_material(name: str) -> Material:
    """The material called `name`; ValueError naming the valid ones otherwise."""
    try:
        return MATERIALS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown material {name!r}; valid: {', '.join(sorted(MATERIALS))}") from None

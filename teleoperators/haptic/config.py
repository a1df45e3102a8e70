"""The haptic-device interface (pure parts): what a device is, and its simulated stand-in's hand model.

A haptic device is both a position source and a force sink:

    read() -> (position_m (3,), buttons)   the handle's position in the robot's world axes, device metres
    render_force(force_n (3,))             the force to put on the pilot's hand, world axes, newtons
    max_force_n                            what it can render continuously (the feed clamps to it)

Its position drives the pilot's command by position control (teleoperators.live: workspace scaling,
bumpless strokes, a clutch); button 0 held is the deadman, button 1 the clutch.

`SimulatedHaptic` stands in for a device in the tests and in scenarios with `source = "haptic_sim"`: a hand
holds its handle and follows `hand_m(t)` (by default a 3 cm circle every 8 s), but compliantly, so the
handle sits at hand + F / HAND_STIFFNESS_N_M: the force it is given pushes the hand back, as a real hand
yields. Every force
it received is kept with the time it arrived.
"""

from __future__ import annotations

HAND_STIFFNESS_N_M = 300.0
"""A relaxed grip's stiffness (hundreds of N/m for the human arm at the hand: Mussa-Ivaldi, Hogan & Bizzi,
J. Neurosci. 5(10), 1985, measured 300–700 N/m in the horizontal plane)."""
SIM_MAX_FORCE_N = 12.0
"""The simulated device's continuous force, an Omega.7's translational rating (Force Dimension)."""


def handle_position(hand_m, force_n, stiffness_n_m: float = HAND_STIFFNESS_N_M) -> tuple[float, float, float]:
    """Where a compliant hand holding the handle at `hand_m` lets it sit under `force_n`."""
    return tuple(h + f / stiffness_n_m for h, f in zip(hand_m, force_n, strict=True))

"""A haptic device as a pilot: a position source and a force sink (`render_force`); a simulated one."""

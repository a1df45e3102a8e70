"""A gamepad as a rate-control pilot through pygame-ce (SDL): sticks, deadman and e-stop buttons, rumble."""

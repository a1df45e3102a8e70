"""The keyboard as a rate-control pilot through pynput: held keys drive, space is the deadman, Esc stops."""

"""A 3Dconnexion SpaceMouse as a pilot through pyspacemouse (hidapi): rate or position control, a clutch."""

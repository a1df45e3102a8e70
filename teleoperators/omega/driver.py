"""`OmegaDevice`: the haptic-device interface over Force Dimension's SDK (the PyPI package
`forcedimension-core`, which loads the SDK's own shared library; no registry here has that library, so this
adapter has never run against a device: it is written from the package's documented API).

Install: `pip install forcedimension-core --no-deps` plus `pydantic` and `typing-extensions`, and Force
Dimension's SDK (its `libdhd`) where the package finds it; not the package's `numpy` extra, which pins
numpy < 2. The device frame (x toward the user, y to the user's right, z up) is turned into the robot's
(x away from the user, y to the left, z up) by negating x and y, both ways.
"""

from __future__ import annotations

from teleoperators.devices import DeviceError, require

OMEGA_MAX_FORCE_N = 12.0  # Omega.7 continuous translational force (Force Dimension data sheet)


class OmegaDevice:
    max_force_n = OMEGA_MAX_FORCE_N

    def __init__(self) -> None:
        self.dhd = None
        self._pos = [0.0, 0.0, 0.0]

    def open(self) -> None:
        require("omega")
        from forcedimension_core import dhd

        if dhd.open() < 0:
            raise DeviceError(f"no Force Dimension device: {dhd.errorGetLastStr()}")
        dhd.enableForce(True)
        self.dhd = dhd

    def read(self):
        self.dhd.getPosition(self._pos)
        x, y, z = self._pos
        return (-x, -y, z), (bool(self.dhd.getButton(0)), bool(self.dhd.getButton(1)))

    def render_force(self, force_n) -> None:
        fx, fy, fz = force_n
        self.dhd.setForce([-fx, -fy, fz])

    def close(self) -> None:
        if self.dhd is not None:
            self.dhd.setForce([0.0, 0.0, 0.0])
            self.dhd.close()
            self.dhd = None

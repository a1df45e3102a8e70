"""The SpaceMouse reader: pyspacemouse (its device class over hidapi, through easyhid) on the reader thread.

The SpaceMouse reports only changes, so between reports the reader re-issues the last state on every poll:
a pilot who holds the cap still is still there. An unplugged device (a failed HID read) releases the
pilot at once. Needs read access to the hidraw device (a udev rule for 3Dconnexion's vendor ids 046d and
256f; see the README).
"""

from __future__ import annotations

import logging

from teleoperators.devices import ThreadedReader, require
from teleoperators.spacemouse.config import SpaceMouseConfig, spacemouse_sample

log = logging.getLogger(__name__)


def open_spacemouse(device_index: int):
    """The `device_index`-th SpaceMouse pyspacemouse finds, in ROS's axis convention (REP 103)."""
    pyspacemouse = require("spacemouse")
    from pyspacemouse.types import AxisConvention

    return pyspacemouse.open(device_index=device_index, axis_convention=AxisConvention.ROS)


class SpaceMouseReader(ThreadedReader):
    poll_s = 0.002

    def __init__(self, name: str, scenario_cfg, opener=None) -> None:
        super().__init__()
        self.name = name
        self.cfg = SpaceMouseConfig(control=scenario_cfg.control_mode)
        index = scenario_cfg.device_index
        self.opener = opener or (lambda: open_spacemouse(index))
        self.dev = None

    def open(self) -> None:
        self.dev = self.opener()
        log.info("%s: %s", self.name, self.dev.describe_connection())

    def poll(self):
        if self.dev is None:
            return None, False, False
        try:
            st = self.dev.read()
        except Exception as exc:  # easyhid raises on a device that went away
            log.warning("%s: SpaceMouse lost (%s): released", self.name, exc)
            self.dev = None
            return None, False, False
        sample = spacemouse_sample(self.next_seq(), (st.x, st.y, st.z), tuple(st.buttons), self.cfg)
        return sample, False, True

    def shutdown(self) -> None:
        if self.dev is not None:
            self.dev.close()

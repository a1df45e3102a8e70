"""The gamepad reader: SDL's GameController API (pygame-ce) on the reader's own thread (SDL wants one).

`SDL_VIDEODRIVER=dummy` and background joystick events are set before SDL starts, so no window is needed
and a pad keeps working while another window has the focus. A pad that is unplugged (SDL's
CONTROLLERDEVICEREMOVED) leaves the pilot released at once; one plugged in again is taken up on its own.
"""

from __future__ import annotations

import argparse
import logging
import os

from teleoperators.devices import ThreadedReader, require
from teleoperators.gamepad.config import GamepadConfig, estop_pressed, gamepad_sample, rumble_intensity

log = logging.getLogger(__name__)

RUMBLE_REFRESH_S = 0.1  # a rumble lasts this long unless renewed: a stopped station stops the motors
RUMBLE_STEP = 1.0 / 64.0  # intensity changes smaller than this are not re-sent


def init_sdl():
    """pygame with SDL's joystick subsystem, headless. Returns the pygame module."""
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("SDL_JOYSTICK_ALLOW_BACKGROUND_EVENTS", "1")
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    pygame = require("gamepad")
    pygame.display.init()  # the event queue (hot-plug) needs it; the dummy driver opens no window
    pygame.joystick.init()
    from pygame._sdl2 import controller

    controller.init()
    return pygame


class GamepadReader(ThreadedReader):
    poll_s = 0.002

    def __init__(self, name: str, scenario_cfg, cfg: GamepadConfig | None = None) -> None:
        super().__init__()
        self.name = name
        self.index = scenario_cfg.device_index
        self.cfg = cfg or GamepadConfig()
        self.max_force_n = scenario_cfg.max_force_n or self.cfg.max_force_n
        self.pg = None
        self.js = None
        self._rumble = 0.0
        self._rumble_sent_ns = 0

    def open(self) -> None:
        self.pg = init_sdl()

    def _attach(self) -> None:
        from pygame._sdl2 import controller

        if (
            self.js is None
            and self.pg.joystick.get_count() > self.index
            and controller.is_controller(self.index)
        ):
            self.js = controller.Controller(self.index)
            log.info("%s: gamepad %r", self.name, self.js.name)

    def poll(self):
        pg = self.pg
        pg.event.pump()
        for ev in pg.event.get((pg.CONTROLLERDEVICEADDED, pg.CONTROLLERDEVICEREMOVED)):
            if ev.type == pg.CONTROLLERDEVICEREMOVED and self.js is not None and not self.js.attached():
                log.warning("%s: gamepad unplugged: released", self.name)
                self.js = None
        if self.js is not None and not self.js.attached():
            self.js = None
        self._attach()
        js = self.js
        if js is None:
            return None, False, False
        axes = tuple(js.get_axis(i) / 32767.0 for i in range(6))
        buttons = tuple(bool(js.get_button(i)) for i in range(15))
        return (
            gamepad_sample(self.next_seq(), axes, buttons, self.cfg),
            estop_pressed(buttons, self.cfg),
            True,
        )

    def send_force(self, force_n) -> None:
        if self.js is None:
            return
        import time

        k = rumble_intensity(force_n, self.max_force_n)
        now = time.monotonic_ns()
        if abs(k - self._rumble) < RUMBLE_STEP and now - self._rumble_sent_ns < RUMBLE_REFRESH_S * 0.5e9:
            return
        self._rumble, self._rumble_sent_ns = k, now
        if k <= 0.0:
            self.js.stop_rumble()
        else:
            self.js.rumble(k, k, int(RUMBLE_REFRESH_S * 1e3))

    def shutdown(self) -> None:
        if self.pg is not None:
            from pygame._sdl2 import controller

            controller.quit()
            self.pg.joystick.quit()


def main(argv: list[str] | None = None) -> int:
    """`python -m teleoperators.gamepad.driver --list`: the pads SDL sees, with their axes and buttons."""
    ap = argparse.ArgumentParser(prog="python -m teleoperators.gamepad.driver")
    ap.add_argument("--list", action="store_true")
    ap.parse_args(argv)
    pg = init_sdl()
    from pygame._sdl2 import controller

    pg.event.pump()
    for i in range(pg.joystick.get_count()):
        js = pg.joystick.Joystick(i)
        kind = (
            "game controller" if controller.is_controller(i) else "joystick without an SDL mapping (unused)"
        )
        print(f"{i}: {js.get_name()!r}: {kind}, {js.get_numaxes()} axes, {js.get_numbuttons()} buttons")  # noqa: T201
    if not pg.joystick.get_count():
        print("no gamepad found")  # noqa: T201
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

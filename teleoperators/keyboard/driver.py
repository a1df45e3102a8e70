"""The keyboard reader: a pynput listener keeps the set of held keys; the reader thread samples it.

pynput listens to the whole desktop session (X11 through the RECORD extension, or the platform's own hook),
so the station needs no window of its own; on X11 it needs `DISPLAY`. Key repeat does not matter: a key
counts as held from its press to its release. If the listener stops (the X server went away), the pilot
is released.
"""

from __future__ import annotations

import threading

from teleoperators.devices import ThreadedReader, require
from teleoperators.keyboard.config import KeyboardConfig, estop_pressed, keyboard_sample


def key_name(key) -> str | None:
    """pynput's key as our name: its character (lower case) or the special key's name."""
    char = getattr(key, "char", None)
    if char:
        return char.lower()
    name = getattr(key, "name", None)
    return name


class KeyboardReader(ThreadedReader):
    poll_s = 0.002

    def __init__(self, name: str, scenario_cfg, cfg: KeyboardConfig | None = None) -> None:
        super().__init__()
        self.name = name
        self.cfg = cfg or KeyboardConfig()
        self._held: set[str] = set()
        self._keys_lock = threading.Lock()
        self.listener = None

    def _press(self, key) -> None:
        n = key_name(key)
        if n:
            with self._keys_lock:
                self._held.add(n)

    def _release(self, key) -> None:
        n = key_name(key)
        if n:
            with self._keys_lock:
                self._held.discard(n)

    def open(self) -> None:
        require("keyboard")
        from pynput import keyboard

        self.listener = keyboard.Listener(on_press=self._press, on_release=self._release)
        self.listener.start()
        self.listener.wait()  # until it listens

    def poll(self):
        if self.listener is None or not self.listener.running:
            return None, False, False
        with self._keys_lock:
            held = frozenset(self._held)
        return keyboard_sample(self.next_seq(), held, self.cfg), estop_pressed(held, self.cfg), True

    def shutdown(self) -> None:
        if self.listener is not None:  # on X11 it returns at the next event the server sends (daemon)
            self.listener.stop()
            self.listener.join(timeout=0.5)

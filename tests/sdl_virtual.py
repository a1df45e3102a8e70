"""An SDL virtual joystick in this process, through the SDL that pygame-ce bundles (ctypes; SDL ≥ 2.24).

This kernel has no uinput, so no virtual input device exists for the OS; SDL's own virtual joysticks are
seen by SDL exactly as a plugged-in pad (hot-plug events, axes, buttons, rumble), which is what the
gamepad reader uses. The rumble callback records each intensity pair SDL hands the "device".
"""

from __future__ import annotations

import ctypes
import glob
import os
import threading

import pygame

SDL_JOYSTICK_TYPE_GAMECONTROLLER = 1
SDL_VIRTUAL_JOYSTICK_DESC_VERSION = 1
RUMBLE = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_uint16, ctypes.c_uint16)
VOIDP_FN = ctypes.c_void_p  # callbacks we do not implement: NULL


class VirtualJoystickDesc(ctypes.Structure):
    _fields_ = [
        ("version", ctypes.c_uint16),
        ("type", ctypes.c_uint16),
        ("naxes", ctypes.c_uint16),
        ("nbuttons", ctypes.c_uint16),
        ("nhats", ctypes.c_uint16),
        ("vendor_id", ctypes.c_uint16),
        ("product_id", ctypes.c_uint16),
        ("padding", ctypes.c_uint16),
        ("button_mask", ctypes.c_uint32),
        ("axis_mask", ctypes.c_uint32),
        ("name", ctypes.c_char_p),
        ("userdata", ctypes.c_void_p),
        ("Update", VOIDP_FN),
        ("SetPlayerIndex", VOIDP_FN),
        ("Rumble", RUMBLE),
        ("RumbleTriggers", VOIDP_FN),
        ("SetLED", VOIDP_FN),
        ("SendEffect", VOIDP_FN),
    ]


def sdl_library() -> ctypes.CDLL:
    """The SDL2 that pygame-ce loaded (the same handle: dlopen of the same file)."""
    libs = os.path.join(os.path.dirname(os.path.dirname(pygame.__file__)), "pygame_ce.libs")
    (path,) = glob.glob(os.path.join(libs, "libSDL2-2*.so*"))
    sdl = ctypes.CDLL(path)
    sdl.SDL_JoystickAttachVirtualEx.argtypes = [ctypes.POINTER(VirtualJoystickDesc)]
    sdl.SDL_JoystickAttachVirtualEx.restype = ctypes.c_int
    sdl.SDL_JoystickDetachVirtual.argtypes = [ctypes.c_int]
    sdl.SDL_JoystickOpen.argtypes = [ctypes.c_int]
    sdl.SDL_JoystickOpen.restype = ctypes.c_void_p
    sdl.SDL_JoystickClose.argtypes = [ctypes.c_void_p]
    sdl.SDL_JoystickSetVirtualAxis.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_int16]
    sdl.SDL_JoystickSetVirtualButton.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_uint8]
    sdl.SDL_GetError.restype = ctypes.c_char_p
    return sdl


class VirtualPad:
    """A 6-axis, 12-button virtual pad; `rumbles` holds every (low, high) SDL asked it to play, in [0, 1]."""

    def __init__(self, naxes: int = 6, nbuttons: int = 12) -> None:
        self.sdl = sdl_library()
        self.rumbles: list[tuple[float, float]] = []
        self._lock = threading.Lock()

        def on_rumble(_userdata, low: int, high: int) -> int:
            with self._lock:
                self.rumbles.append((low / 65535.0, high / 65535.0))
            return 0

        self._cb = RUMBLE(on_rumble)  # kept alive as long as the pad
        self.desc = VirtualJoystickDesc(
            version=SDL_VIRTUAL_JOYSTICK_DESC_VERSION,
            type=SDL_JOYSTICK_TYPE_GAMECONTROLLER,
            naxes=naxes,
            nbuttons=nbuttons,
            name=b"teleop virtual pad",
            Rumble=self._cb,
        )
        self.index = self.sdl.SDL_JoystickAttachVirtualEx(ctypes.byref(self.desc))
        if self.index < 0:
            raise RuntimeError(f"SDL_JoystickAttachVirtualEx: {self.sdl.SDL_GetError().decode()}")
        self.handle = self.sdl.SDL_JoystickOpen(self.index)
        if not self.handle:
            raise RuntimeError(f"SDL_JoystickOpen: {self.sdl.SDL_GetError().decode()}")

    def axis(self, i: int, value: float) -> None:
        """Set axis i to value in [−1, 1]."""
        raw = int(max(-32768, min(32767, round(value * 32767))))
        self.sdl.SDL_JoystickSetVirtualAxis(self.handle, i, raw)

    def button(self, i: int, down: bool) -> None:
        self.sdl.SDL_JoystickSetVirtualButton(self.handle, i, 1 if down else 0)

    def recorded_rumbles(self) -> list[tuple[float, float]]:
        with self._lock:
            return list(self.rumbles)

    def detach(self) -> None:
        if self.handle:
            self.sdl.SDL_JoystickClose(self.handle)
            self.handle = None
        self.sdl.SDL_JoystickDetachVirtual(self.index)

"""The latest sample of a live source, handed from its reader process to the station through shared memory.

A reader in a child process keeps a busy page (parsing, a flood of messages) off the station's GIL. The
hand-over is a seqlock on a memory-mapped file: the writer makes the counter odd, writes, makes it even; a
reader retries while the counter is odd or changed under it. One writer per slot; readers never block it.
Python issues no memory barriers: this relies on x86's store order (x86-64 is what the project runs on);
a weakly ordered CPU (ARM) would need a lock or atomics here.

`SampleSlot`: seq, the host receive time, the device position, enable, clutch, whether a page is connected,
and an e-stop request counter. `BlobSlot`: a length-prefixed byte string (the console's view, station →
page). Neither reads a clock.
"""

from __future__ import annotations

import mmap
import os
import struct
from dataclasses import dataclass
from pathlib import Path

_COUNTER = struct.Struct("<Q")
_SAMPLE = struct.Struct("<qqdddBBBxIB")  # seq, recv_ns, x, y, z, enable, clutch, connected, estop n, engage
_BLOB_LEN = struct.Struct("<I")
SAMPLE_SLOT_BYTES = _COUNTER.size + _SAMPLE.size
BLOB_MAX_BYTES = 16384
_RETRIES = 100


@dataclass(frozen=True)
class SlotReading:
    seq: int
    """−1: nothing written yet."""
    recv_ns: int
    device_m: tuple[float, float, float]
    enable: bool
    clutch: bool
    connected: bool
    estop_requests: int
    """Counts the page's e-stop presses and resets; the latest one is `estop_engage`."""
    estop_engage: bool


def _map(path: Path, size: int, create: bool) -> mmap.mmap:
    if create:
        with open(path, "wb") as f:
            f.write(b"\0" * size)
    fd = os.open(path, os.O_RDWR)
    try:
        return mmap.mmap(fd, size)
    finally:
        os.close(fd)


class _Seqlock:
    def __init__(self, path: str | Path, size: int, create: bool) -> None:
        self.path = Path(path)
        self._mm = _map(self.path, size, create)
        self._last = None

    def _write(self, pack) -> None:
        mm = self._mm
        (n,) = _COUNTER.unpack_from(mm, 0)
        _COUNTER.pack_into(mm, 0, n + 1)  # odd: writing
        pack(mm)
        _COUNTER.pack_into(mm, 0, n + 2)

    def _read(self, unpack):
        """The latest whole write; if the writer is caught mid-write (preempted there) for `_RETRIES`
        tries, the previous whole one, so a reader never waits on the writer."""
        mm = self._mm
        for k in range(_RETRIES if self._last is not None else 100 * _RETRIES):
            (a,) = _COUNTER.unpack_from(mm, 0)
            if a & 1:
                if k % 10 == 9:
                    os.sched_yield()  # a first read has nothing to fall back on: let the writer finish
                continue
            value = unpack(mm)
            (b,) = _COUNTER.unpack_from(mm, 0)
            if a == b:
                self._last = (a, value)
                return a, value
        if self._last is None:
            raise RuntimeError(f"{self.path}: the writer never finished a first write")
        return self._last

    def close(self) -> None:
        self._mm.close()


class SampleSlot(_Seqlock):
    """The latest device sample (module docstring)."""

    def __init__(self, path: str | Path, create: bool = False) -> None:
        super().__init__(path, SAMPLE_SLOT_BYTES, create)
        if create:
            self.write(-1, 0, (0.0, 0.0, 0.0), False, False, False, 0, False)

    def write(self, seq, recv_ns, device_m, enable, clutch, connected, estop_requests, estop_engage) -> None:
        values = (seq, recv_ns, *device_m, enable, clutch, connected, estop_requests, estop_engage)
        self._write(lambda mm: _SAMPLE.pack_into(mm, _COUNTER.size, *values))

    def read(self) -> SlotReading:
        _, v = self._read(lambda mm: _SAMPLE.unpack_from(mm, _COUNTER.size))
        seq, recv_ns, x, y, z, enable, clutch, connected, n, engage = v
        return SlotReading(
            seq, recv_ns, (x, y, z), bool(enable), bool(clutch), bool(connected), n, bool(engage)
        )


class BlobSlot(_Seqlock):
    """The latest byte string, at most BLOB_MAX_BYTES; `read` also gives its write counter."""

    def __init__(self, path: str | Path, create: bool = False) -> None:
        super().__init__(path, _COUNTER.size + _BLOB_LEN.size + BLOB_MAX_BYTES, create)

    def write(self, data: bytes) -> None:
        if len(data) > BLOB_MAX_BYTES:
            raise ValueError(f"{len(data)} bytes exceed the slot's {BLOB_MAX_BYTES}")
        start = _COUNTER.size + _BLOB_LEN.size

        def pack(mm) -> None:
            _BLOB_LEN.pack_into(mm, _COUNTER.size, len(data))
            mm[start : start + len(data)] = data

        self._write(pack)

    def read(self) -> tuple[int, bytes]:
        start = _COUNTER.size + _BLOB_LEN.size

        def unpack(mm) -> bytes:
            (n,) = _BLOB_LEN.unpack_from(mm, _COUNTER.size)
            return bytes(mm[start : start + min(n, BLOB_MAX_BYTES)])

        return self._read(unpack)

"""Console settings (scenario `[console]`)."""

from __future__ import annotations

from dataclasses import dataclass

LOOPBACK_HOSTS = ("127.0.0.1", "::1", "localhost")


@dataclass(frozen=True)
class ConsoleConfig:
    host: str = "127.0.0.1"
    """Where the console listens; anything but loopback needs the secure profile (TLS, a credential)."""
    port: int = 8780
    """The station's console port (0: any free one; the URL is printed either way)."""
    view_rate_hz: float = 30.0
    """How often the station writes the view each page draws."""
    max_message_bytes: int = 512
    """A page message longer than this is rejected (`oversized`) before it is parsed."""
    max_rate_hz: float = 250.0
    """Sustained messages a second one page may send (burst `max_burst`); beyond: `too_fast`."""
    max_burst: int = 50
    device_range_m: float = 2.0
    """|x|, |y|, |z| of a device sample beyond this: `out_of_range`."""

    @property
    def loopback(self) -> bool:
        return self.host in LOOPBACK_HOSTS

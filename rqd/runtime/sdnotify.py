"""systemd's notify protocol (sd_notify): READY=1, WATCHDOG=1, STATUS=..., STOPPING=1.

Without systemd (no ``NOTIFY_SOCKET``) every call is a no-op, so rqd runs the same from a
terminal. The watchdog interval comes from ``WATCHDOG_USEC`` (set by systemd when the unit
has ``WatchdogSec=``); the control loop itself feeds it, so a hung loop trips it.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping


class Notifier:
    """Sends datagrams to systemd's notify socket; never raises, never blocks."""

    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        e = os.environ if env is None else env
        addr = e.get("NOTIFY_SOCKET", "")
        self._addr: str | None = None
        self._sock: socket.socket | None = None
        if addr:
            # "@name" is an abstract socket
            self._addr = "\0" + addr[1:] if addr.startswith("@") else addr
            try:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            except OSError:
                self._sock = None
        usec = e.get("WATCHDOG_USEC", "")
        pid = e.get("WATCHDOG_PID", "")
        self.watchdog_interval: float | None = None
        if usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid())):
            self.watchdog_interval = int(usec) / 1e6
        self.errors = 0

    @property
    def enabled(self) -> bool:
        """True when running under systemd with a notify socket."""
        return self._sock is not None

    def notify(self, **fields: str | int) -> bool:
        """Send KEY=VALUE lines; True if the datagram went out."""
        if self._sock is None or self._addr is None:
            return False
        msg = "\n".join(f"{k.upper()}={v}" for k, v in fields.items()).encode()
        try:
            self._sock.sendto(msg, self._addr)
            return True
        except OSError:
            self.errors += 1
            return False

    def ready(self, status: str = "") -> bool:
        """READY=1 (plus STATUS when given)."""
        return self.notify(ready=1, **({"status": status} if status else {}))

    def watchdog(self) -> bool:
        """WATCHDOG=1."""
        return self.notify(watchdog=1)

    def status(self, text: str) -> bool:
        """STATUS=text (one line)."""
        return self.notify(status=text.replace("\n", " "))

    def stopping(self) -> bool:
        """STOPPING=1."""
        return self.notify(stopping=1)

    def close(self) -> None:
        """Close the socket."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None

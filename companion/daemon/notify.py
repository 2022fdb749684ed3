"""The systemd notification protocol (sd_notify): READY, WATCHDOG, STATUS, STOPPING over NOTIFY_SOCKET.

A few lines, as the design allows: one datagram per message to the socket systemd passes in the
environment (an abstract socket when it starts with '@'). Outside systemd every call is a no-op.
"""

from __future__ import annotations

import os
import socket


class Notifier:
    """Sends sd_notify datagrams; silent when not started by systemd (no NOTIFY_SOCKET)."""

    def __init__(self, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        address = env.get("NOTIFY_SOCKET", "")
        self._address: str | bytes | None = None
        if address:
            self._address = ("\0" + address[1:]) if address.startswith("@") else address
        usec = env.get("WATCHDOG_USEC", "")
        #: Half the watchdog period, as systemd recommends; None when no watchdog is configured.
        self.watchdog_interval_s: float | None = int(usec) / 2e6 if usec.isdigit() and int(usec) > 0 else None
        self.sent = 0
        self.errors = 0

    @property
    def enabled(self) -> bool:
        """Return whether a systemd notify socket was given."""
        return self._address is not None

    def notify(self, message: str) -> bool:
        """Send one newline-separated sd_notify message; return whether it was sent."""
        if self._address is None:
            return False
        try:
            # Non-blocking: a notify socket whose reader lags must never stall the control loop.
            with socket.socket(
                socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC | socket.SOCK_NONBLOCK
            ) as sock:
                sock.sendto(message.encode("utf-8"), self._address)
        except OSError:  # includes BlockingIOError: dropped and counted
            self.errors += 1
            return False
        self.sent += 1
        return True

    def ready(self, status: str = "") -> bool:
        """Tell systemd the service is up (Type=notify)."""
        return self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def watchdog(self) -> bool:
        """Pet the watchdog (WatchdogSec=)."""
        return self.notify("WATCHDOG=1")

    def status(self, text: str) -> bool:
        """Set the one-line status shown by ``systemctl status``."""
        return self.notify(f"STATUS={text}")

    def stopping(self) -> bool:
        """Tell systemd the service is shutting down."""
        return self.notify("STOPPING=1")

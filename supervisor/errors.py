"""The service's build and start errors (their messages say what to fix)."""

from __future__ import annotations


class ServiceError(RuntimeError):
    """The service could not be built or started (the message says what to fix)."""


class RateError(ServiceError):
    """The configured loop rate leaves the numeric cycle less than its share of the period."""

    def __init__(self, message: str, cycle_s: float, highest_rate_hz: float) -> None:
        super().__init__(message)
        self.cycle_s = cycle_s  # median numeric cycle measured at build, s
        self.highest_rate_hz = highest_rate_hz  # the highest rate whose share it fits, Hz

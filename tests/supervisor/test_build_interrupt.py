"""Ctrl-C during the service's build ends the command even when the build's code swallowed
the KeyboardInterrupt (a finalizer or a library's broad ``except`` where it landed)."""

from __future__ import annotations

import os
import signal
import time

import pytest

from crguard.supervisor.cli_service import _BuildInterrupt


class _Built:
    """What the build returns, as far as the guard sees it: something to stop."""

    def __init__(self) -> None:
        self.stopped = False

    def stop(self) -> None:
        self.stopped = True


def _sigint_swallowed() -> None:
    try:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.5)  # the handler runs in this thread before the sleep ends
    except KeyboardInterrupt:
        pass


def test_a_swallowed_interrupt_still_stops_the_built_service_before_its_loop() -> None:
    built = _Built()
    before = signal.getsignal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt), _BuildInterrupt() as guard:
        _sigint_swallowed()
        assert guard.received
        guard.interrupted(built)
    assert built.stopped
    assert signal.getsignal(signal.SIGINT) is before  # the previous handler is back


def test_without_an_interrupt_the_build_goes_on() -> None:
    built = _Built()
    with _BuildInterrupt() as guard:
        guard.interrupted(built)
    assert not built.stopped and not guard.received

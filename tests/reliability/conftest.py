"""Reliability tests: every test here runs under the drivers' leak check (sockets, buses,
threads)."""

from crguard.drivers.testing import leak_check  # noqa: F401  (autouse fixture)

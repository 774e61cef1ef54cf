"""Driver tests: every test here runs under the leak check (sockets, python-can buses, threads)."""

from crguard.drivers.testing import leak_check  # noqa: F401  (autouse fixture)

"""`python -m crguard.supervisor` is the `crguard` command."""

from crguard.supervisor.cli import INTERRUPTED, entry

code = entry()
if code == INTERRUPTED:
    # CPython sets a runtime flag when a KeyboardInterrupt ends code run by a string exec (a
    # dataclass or namedtuple being built while Ctrl-C lands), even when a caller catches it;
    # under `python -m`, Py_RunMain then re-kills the process with SIGINT at exit (status -2
    # instead of the documented 130). Each string exec clears the flag at its start.
    exec("pass", {})  # noqa: S102 - a constant, to clear that flag
raise SystemExit(code)

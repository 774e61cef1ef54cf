"""`python -m crguard.supervisor` is the `crguard` command."""

from crguard.supervisor.cli import entry

raise SystemExit(entry())

"""`python -m crguard.supervisor` is the `crguard` command."""

from crguard.supervisor.cli import main

raise SystemExit(main())

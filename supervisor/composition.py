"""The composition root: the service joined to its REST front end.

The core (`crguard.supervisor.service` and what it uses) holds a REST front end only through
`crguard.supervisor.handle.RestLauncher` and never imports `crguard.supervisor.api`; the CLI and
the simulation build their service here. The import-linter contracts in `pyproject.toml`
([tool.importlinter], run by `.ci/test`) hold that layering.
"""

from __future__ import annotations

from typing import Any

from crguard.supervisor.api.hosting import launch_rest
from crguard.supervisor.config import LoadedConfig
from crguard.supervisor.service import Service


def build_service(loaded: LoadedConfig, *, token: str | None, rest: bool = True,
                  **kwargs: Any) -> Service:
    """Build the service of `loaded`, serving REST as `loaded.service.api` says unless
    `rest=False`; other keyword arguments go to `Service`."""
    return Service(loaded, token=token, rest=launch_rest if rest else None, **kwargs)

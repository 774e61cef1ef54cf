"""The REST front end the composition root hands to the service: a server process of its own
(`api.process: true`, the default) or a server thread in the service's process."""

from __future__ import annotations

from crguard.supervisor.api.process import ApiProcess
from crguard.supervisor.api.server import ApiServer, start_api
from crguard.supervisor.handle import LocalService, RestEndpoint, ServiceHandle
from crguard.supervisor.settings import ApiSettings


class InThreadRest:
    """A uvicorn server on a thread of the service's process, started by `wait_serving` (at
    the service's start), so nothing serves before the loop can answer."""

    def __init__(self, handle: ServiceHandle, settings: ApiSettings, token: str | None) -> None:
        self._handle = handle
        self._settings = settings
        self._token = token
        self.server: ApiServer | None = None

    @property
    def url(self) -> str | None:
        return self.server.url if self.server is not None else None

    def wait_serving(self) -> InThreadRest:
        if self.server is None:
            self.server = start_api(self._handle, self._settings, self._token)
        return self

    def health_reason(self) -> str | None:
        """Why the server thread is not serving (None: it is, or it is not started yet)."""
        if self.server is None or self.server.running:
            return None
        return "the REST server thread has ended"

    def stop(self) -> None:
        server, self.server = self.server, None
        if server is not None:
            server.stop()

    def close(self) -> None:
        self.stop()


def launch_rest(handle: ServiceHandle, settings: ApiSettings, token: str | None) -> RestEndpoint:
    """The service's REST front end as `settings.process` asks: a process launched now (its
    imports and bind overlap the rest of the build) or a thread started at the service's start.
    A `crguard.supervisor.handle.RestLauncher`."""
    if settings.process:
        note = handle.note if isinstance(handle, LocalService) else None
        return ApiProcess(handle, settings, token, note=note).launch()
    return InThreadRest(handle, settings, token)

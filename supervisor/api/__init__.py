"""REST/WebSocket API of the supervisor: `create_app`, the service handle, the server runner."""

from crguard.supervisor.api.app import create_app
from crguard.supervisor.api.server import ApiServer, start_api
from crguard.supervisor.handle import LocalService, ServiceHandle

__all__ = ["ApiServer", "LocalService", "ServiceHandle", "create_app", "start_api"]

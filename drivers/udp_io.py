"""UDP socket helpers shared by drivers, command outputs and the simulated robot's emitters.

Receivers are bound, non-blocking, with an enlarged receive buffer; senders are connected so
each send skips address resolution. Ports are plain UDP port numbers; 0 binds a free port
(read it back from `bound_address`).
"""

from __future__ import annotations

import socket

from pydantic import Field

from crguard.configs import StrictFrozen

DEFAULT_RECEIVE_BUFFER_BYTES = 1 << 20


class UdpTarget(StrictFrozen):
    """Where a sender sends to."""

    host: str = "127.0.0.1"
    port: int = Field(ge=1, le=65535)


def open_udp_receiver(
    host: str, port: int, receive_buffer_bytes: int = DEFAULT_RECEIVE_BUFFER_BYTES
) -> socket.socket:
    """A bound, non-blocking UDP socket; raises OSError if the address is taken."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, receive_buffer_bytes)
        sock.bind((host, port))
        sock.setblocking(False)
    except OSError:
        sock.close()
        raise
    return sock


def open_udp_sender(target: UdpTarget) -> socket.socket:
    """A non-blocking UDP socket connected to `target`."""
    infos = socket.getaddrinfo(target.host, target.port, type=socket.SOCK_DGRAM)
    if not infos:
        raise OSError(f"cannot resolve {target.host}:{target.port}")
    family, _, _, _, address = infos[0]
    sock = socket.socket(family, socket.SOCK_DGRAM)
    try:
        sock.connect(address)
        sock.setblocking(False)
    except OSError:
        sock.close()
        raise
    return sock

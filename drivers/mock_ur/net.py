"""A small threaded TCP server for the mock controller: one thread per client, loopback by default."""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import socket
import threading
from collections.abc import Callable

log = logging.getLogger(__name__)

Handler = Callable[[socket.socket], None]


def address_family(host: str) -> socket.AddressFamily:
    """AF_INET6 for an IPv6 literal (`::1`), else AF_INET: an IPv4 socket cannot bind `::1`."""
    try:
        return socket.AF_INET6 if isinstance(ipaddress.ip_address(host), ipaddress.IPv6Address) else socket.AF_INET
    except ValueError:
        return socket.AF_INET  # a host name: bind resolves it as IPv4, as before


class TcpServer:
    """Accepts clients and runs `handler(sock)` for each on its own daemon thread."""

    def __init__(self, name: str, host: str, port: int, handler: Handler) -> None:
        self.name = name
        self.host = host
        self._requested_port = port
        self._handler = handler
        self._listener: socket.socket | None = None
        self._clients: set[socket.socket] = set()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._closing = False

    @property
    def port(self) -> int:
        assert self._listener is not None, "server not started"
        return self._listener.getsockname()[1]

    def start(self) -> None:
        sock = socket.socket(address_family(self.host), socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((self.host, self._requested_port))
        except OSError:
            sock.close()
            raise
        sock.listen(8)
        self._listener = sock
        self._thread = threading.Thread(target=self._accept_loop, name=f"mock-{self.name}", daemon=True)
        self._thread.start()

    def _accept_loop(self) -> None:
        assert self._listener is not None
        while not self._closing:
            try:
                client, _ = self._listener.accept()
            except OSError:
                return
            client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                if self._closing:
                    client.close()
                    return
                self._clients.add(client)
            threading.Thread(target=self._serve, args=(client,), name=f"mock-{self.name}-client",
                             daemon=True).start()

    def _serve(self, client: socket.socket) -> None:
        try:
            self._handler(client)
        except OSError:
            pass
        except Exception:  # a bug in a handler must not take the server down
            log.exception("mock %s handler failed", self.name)
        finally:
            with self._lock:
                self._clients.discard(client)
            with contextlib.suppress(OSError):
                client.close()

    def drop_clients(self, keep: frozenset[int] = frozenset()) -> None:
        """Close every client connection (fault injection), keep listening. `keep`: the client-side
        port numbers of connections to leave alone (a soak's own observer)."""
        with self._lock:
            clients = list(self._clients)
        for c in clients:
            with contextlib.suppress(OSError):
                if c.getpeername()[1] not in keep:
                    c.shutdown(socket.SHUT_RDWR)

    def close(self) -> None:
        self._closing = True
        if self._listener is not None:
            with contextlib.suppress(OSError):
                self._listener.shutdown(socket.SHUT_RDWR)
            self._listener.close()
        self.drop_clients()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

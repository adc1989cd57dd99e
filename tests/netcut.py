"""A TCP relay on loopback that a test can cut and restore: a tether cut between one companion and its router.

`Relay` listens on an ephemeral port and forwards each connection to a target
port. `Relay.cut` closes every connection (both ends see it at once, as when
a link's carrier drops) and refuses new ones until `Relay.restore`. It runs on
daemon threads of the test process; `Relay.close` stops it.
"""

from __future__ import annotations

import socket
import threading


class Relay:
    """Forward ``127.0.0.1:<port>`` to ``127.0.0.1:<target_port>``; cut and restore on demand."""

    def __init__(self, target_port: int):
        self.target_port = target_port
        self._listener = socket.socket()
        self._listener.bind(("127.0.0.1", 0))
        self._listener.listen(16)
        self.port = self._listener.getsockname()[1]
        self._lock = threading.Lock()
        self._open: list[socket.socket] = []
        self._cut = False
        self._closed = False
        threading.Thread(target=self._accept, name=f"relay {self.port}", daemon=True).start()

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self._listener.accept()
            except OSError:  # closed
                return
            with self._lock:
                refuse = self._cut or self._closed
            if refuse:
                client.close()
                continue
            try:
                upstream = socket.create_connection(("127.0.0.1", self.target_port), timeout=2.0)
            except OSError:
                client.close()
                continue
            upstream.settimeout(None)
            with self._lock:  # a cut made while the upstream was connecting refuses this one too
                refuse = self._cut or self._closed
                if not refuse:
                    self._open += [client, upstream]
            if refuse:
                _close(client)
                _close(upstream)
                continue
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=_pipe, args=(a, b), daemon=True).start()

    def cut(self) -> None:
        """Drop every connection and refuse new ones."""
        with self._lock:
            self._cut = True
            conns, self._open = self._open, []
        for s in conns:
            _close(s)

    def restore(self) -> None:
        with self._lock:
            self._cut = False

    def close(self) -> None:
        with self._lock:
            self._closed = True
        self.cut()
        _close(self._listener)


def _pipe(a: socket.socket, b: socket.socket) -> None:
    try:
        while data := a.recv(65536):
            b.sendall(data)
    except OSError:
        pass
    _close(a)
    _close(b)


def _close(s: socket.socket) -> None:
    try:
        s.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    s.close()

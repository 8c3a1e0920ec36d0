"""A TCP relay between an OPC UA client and its server that can drop the network for a while,
the way a plant floor's does: while it is down nothing crosses in either direction and a new
connection is accepted but hears nothing; what was sent meanwhile is held, as TCP's
retransmissions would hold it, and delivered when the network is back (a connection a side
gave up on is closed then, not before)."""

from __future__ import annotations

import select
import socket
import threading


class DropProxy:
    """Listens on 127.0.0.1:`port` (a free one) and relays to 127.0.0.1:`target_port`."""

    def __init__(self, target_port: int) -> None:
        self._target = target_port
        self._up = threading.Event()
        self._up.set()
        self._stop = threading.Event()
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = self._listener.getsockname()[1]
        self.connections = 0
        threading.Thread(target=self._accept, daemon=True).start()

    def down(self) -> None:
        self._up.clear()

    def up(self) -> None:
        self._up.set()

    def close(self) -> None:
        self._stop.set()
        self._up.set()
        self._listener.close()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                client, _ = self._listener.accept()
            except OSError:
                return
            self.connections += 1
            try:
                server = socket.create_connection(
                    ("127.0.0.1", self._target), timeout=5
                )
            except OSError:
                client.close()
                continue
            for a, b in ((client, server), (server, client)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        held = bytearray()
        eof = False
        try:
            while not self._stop.is_set():
                if not eof:
                    ready, _, _ = select.select([src], [], [], 0.05)
                    if ready:
                        data = src.recv(65536)
                        if data:
                            held += data
                        else:
                            eof = True
                elif not self._up.wait(0.05):
                    continue
                if self._up.is_set():
                    if held:
                        dst.sendall(held)
                        held.clear()
                    if eof:
                        break
        except OSError:
            pass
        finally:
            for s in (src, dst):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                s.close()

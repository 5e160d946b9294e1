"""uvicorn's WebSocket protocol, except that a peer which stops reading is cut off at once.

uvicorn ends a connection with ``transport.close()`` on every path: after the keepalive ping
goes unanswered, after the close handshake times out, when the app returns. ``close()``
first waits for the write buffer to flush, and a peer that has stopped reading (a stalled
network, a client that reads one message in a hundred) never lets it flush: the socket, its
megabytes of kernel buffer and the hub's sender stay tied up, and the client, still reading
through minutes-old samples, never learns it was cut. An HMI showing stale force values as if
they were live is the failure that matters here.

So on the two paths that mean "the peer is not keeping up" (no pong within
``ws_ping_timeout``; no reply to our close frame within the close timeout) this protocol
resets the connection instead: SO_LINGER 0 and ``abort()`` send a TCP RST, which overtakes
the backlog, so the client's next read fails at once and it reconnects to live data. The app
hears ``websocket.disconnect`` with ``KEEPALIVE_CUT`` so the hub can count the cut. When
the app closes a connection whose transport is already paused (the peer has stopped
reading: the hub's "too slow" close), the close frame could not even be queued usefully, so
the connection is reset at once.

Each connection's kernel send buffer is also bounded (``send_buffer_bytes``; Linux would
otherwise let it grow to megabytes for a peer that does not read): it bounds what a stalled
client costs in memory, and lets the backpressure reach the hub within seconds, where its
drop-oldest queue and ``dropped`` notices can act.
"""

from __future__ import annotations

import contextlib
import socket
import struct
from typing import Any

from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol

KEEPALIVE_CUT = (1011, "keepalive ping timeout")  # code and reason the app is told

if not callable(getattr(WebSocketsSansIOProtocol, "keepalive_timeout", None)):
    # The hook this module overrides; without it a stalled client would silently be left
    # behind its backlog again. uvicorn >= 0.44 has it (pyproject.toml).
    raise ImportError("server/wsproto.py needs uvicorn >= 0.44 (sans-I/O keepalive pings)")


class CuttingWebSocketProtocol(WebSocketsSansIOProtocol):
    """``WebSocketsSansIOProtocol`` that resets, rather than waits on, a peer that stopped
    reading. Passed to uvicorn as ``ws=`` (server/cli.py, through ``protocol_class``)."""

    send_buffer_bytes: int | None = None  # SO_SNDBUF for each connection; None: the kernel's

    def connection_made(self, transport: Any) -> None:
        super().connection_made(transport)
        if self.send_buffer_bytes:
            self._sockopt(socket.SO_SNDBUF, self.send_buffer_bytes)

    def keepalive_timeout(self) -> None:
        if self.close_sent or self.transport.is_closing():
            return super().keepalive_timeout()
        super().keepalive_timeout()  # queues the 1011 close frame (it will not get through)
        self._reset(tell_app=KEEPALIVE_CUT)

    async def send(self, message: Any) -> None:
        if (message["type"] == "websocket.close" and self.handshake_complete
                and self.initial_response is None and not self.close_sent
                and not self.writable.is_set() and not self.transport.is_closing()):
            # The transport is paused: the peer has not read what is queued already, and a
            # close frame would wait behind it (uvicorn's own send would wait to queue it).
            self.close_sent = True
            self._reset(tell_app=(message.get("code", 1000), message.get("reason") or ""))
            return
        await super().send(message)
        if message["type"] == "websocket.close" and self.close_timer is not None:
            # The close frame is queued behind whatever the peer has not read yet; if the
            # peer does not answer it in time, reset rather than wait for a flush.
            self.close_timer.cancel()
            self.close_timer = self.loop.call_later(self.close_timeout, self._reset)

    def _reset(self, tell_app: tuple[int, str] | None = None) -> None:
        """Reset the connection. ``tell_app``: the (code, reason) the app's next receive
        gets, ahead of the plain 1005 that uvicorn's connection_lost adds."""
        self.close_timer = None
        if tell_app is not None:
            code, reason = tell_app
            self.queue.put_nowait({"type": "websocket.disconnect", "code": code,
                                   "reason": reason})
        # Linger 0: close() discards the unsent buffer and sends RST instead of a FIN that
        # would wait behind it.
        self._sockopt(socket.SO_LINGER, struct.pack("ii", 1, 0))
        self.transport.abort()

    def _sockopt(self, option: int, value: int | bytes) -> None:
        sock = self.transport.get_extra_info("socket")
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, option, value)


def protocol_class(send_buffer_bytes: int | None) -> type[CuttingWebSocketProtocol]:
    """The protocol class for uvicorn's ``ws=``, with this send-buffer bound (uvicorn makes
    the instances itself, so the setting travels as a class attribute)."""
    return type("CuttingWebSocketProtocol", (CuttingWebSocketProtocol,),
                {"send_buffer_bytes": send_buffer_bytes})

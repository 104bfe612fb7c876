"""The HTTP listening socket: accepted connections must get TCP_NODELAY.

Without it every reply waited ~40 ms: uvicorn writes the headers and the body separately, and
Nagle's algorithm held the body until the client's delayed ACK of the headers.
"""

from __future__ import annotations

import asyncio
import socket

from t2mem_server.http_app import listening_socket


def test_accepted_connections_have_tcp_nodelay():
    async def main() -> int:
        loop = asyncio.get_running_loop()
        seen: asyncio.Future[int] = loop.create_future()

        class Probe(asyncio.Protocol):
            def connection_made(self, transport: asyncio.BaseTransport) -> None:
                sock = transport.get_extra_info("socket")
                seen.set_result(sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY))
                transport.close()

        sock = listening_socket("127.0.0.1", 0)
        server = await loop.create_server(Probe, sock=sock)
        _, writer = await asyncio.open_connection(*sock.getsockname())
        nodelay = await asyncio.wait_for(seen, 10)
        writer.close()
        server.close()
        await server.wait_closed()
        return nodelay

    assert asyncio.run(main()) != 0

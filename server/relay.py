"""A websocket relay from the console's own port to the viser server bound to 127.0.0.1.

The browser needs one port only: FastAPI serves the page, the API and this relay; viser's websocket
server stays private on loopback.
"""

from __future__ import annotations

import asyncio
import contextlib

import websockets
from fastapi import WebSocket, WebSocketDisconnect
from websockets.typing import Subprotocol


async def relay(client: WebSocket, upstream_url: str) -> None:
    """Pump frames both ways between ``client`` and ``upstream_url`` until either side closes."""
    offered = [p.strip() for p in client.headers.get("sec-websocket-protocol", "").split(",") if p.strip()]
    async with websockets.connect(
        upstream_url, subprotocols=[Subprotocol(p) for p in offered] or None, max_size=None, compression=None
    ) as upstream:
        await client.accept(subprotocol=upstream.subprotocol)

        async def to_upstream() -> None:
            try:
                while True:
                    message = await client.receive()
                    if message["type"] == "websocket.disconnect":
                        return
                    if message.get("bytes") is not None:
                        await upstream.send(message["bytes"])
                    elif message.get("text") is not None:
                        await upstream.send(message["text"])
            except WebSocketDisconnect:
                return

        async def to_client() -> None:
            try:
                async for message in upstream:
                    if isinstance(message, bytes):
                        await client.send_bytes(message)
                    else:
                        await client.send_text(message)
            except WebSocketDisconnect:  # the browser went away mid-send
                return

        tasks = [asyncio.create_task(to_upstream()), asyncio.create_task(to_client())]
        _, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for task in pending:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, websockets.ConnectionClosed):
                await task
    with contextlib.suppress(RuntimeError, WebSocketDisconnect):
        await client.close()

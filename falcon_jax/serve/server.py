"""The websocket policy server (openpi's protocol; docs/serving.md).

Per connection: the server sends its metadata (a msgpack map) first; then every binary message
from the client is one observation map of one environment and gets one binary reply,
``{"actions": (k, 7) float32, "server_timing": {...}}``, or a *text* reply naming the problem
(which ``openpi_client`` raises as ``RuntimeError`` and :mod:`falcon_jax.serve.client` as
``ServerError``); the connection stays open after an error. ``{"reset": true}`` alone is a control
message, answered ``{"reset": true}``. HTTP ``GET /healthz`` answers a JSON status.

SIGINT / SIGTERM: stop accepting, answer the batch in flight (queued requests get a
"shutting down" error), then close every connection with code 1001.
"""

from __future__ import annotations

import asyncio
import http
import json
import logging
import signal
import time
from typing import Any

from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from falcon_jax.serve import wire
from falcon_jax.serve.batcher import Batcher, PolicyEngine, RequestError, ShuttingDown

log = logging.getLogger("falcon_jax.serve")

HEALTH_PATH = "/healthz"
# Seconds the shutdown waits for handlers to send the answers of the last batch.
DRAIN_TIMEOUT_S = 10.0


class PolicyServer:
    """Serves one :class:`~falcon_jax.policy.FalconPolicy` to many websocket clients.

    Args:
      policy: the policy.
      host, port: where to listen (port 0: any free port; see :attr:`port` once started).
      max_batch: the most clients served by one policy call.
      batch_wait_ms: how long the oldest request waits for others to share its call (no longer
        than until every connected client has a request queued).
      max_message_bytes: the largest accepted message (a 224² RGB-D + wrist frame is ~0.5 MB).
    """

    def __init__(
        self,
        policy,
        *,
        host: str = "127.0.0.1",
        port: int = 8000,
        max_batch: int = 8,
        batch_wait_ms: float = 2.0,
        max_message_bytes: int = 64 << 20,
    ):
        self.sessions: dict[int, Any] = {}  # client id -> ClientState, only while connected
        self.engine = PolicyEngine(policy, max_batch)
        self.batcher = Batcher(
            self.engine, batch_wait_ms / 1e3, connected_clients=lambda: len(self.sessions)
        )
        self.host, self.port = host, int(port)
        self.max_message_bytes = int(max_message_bytes)
        self.metadata = self.engine.metadata()
        self._busy = 0  # messages received and not yet answered
        self._stopping = False
        self._started = time.time()

    # ------------------------------------------------------------------ HTTP

    def health(self) -> dict:
        return {
            "status": "stopping" if self._stopping else "ok",
            "clients": len(self.sessions),
            "uptime_s": round(time.time() - self._started, 3),
            **{k: int(v) for k, v in self.batcher.stats.items()},
            "metadata": self.metadata,
        }

    def _process_request(self, connection: ServerConnection, request):
        if request.path == HEALTH_PATH:
            response = connection.respond(http.HTTPStatus.OK, json.dumps(self.health()) + "\n")
            del response.headers["Content-Type"]  # Headers is a multi-dict: replace, not add
            response.headers["Content-Type"] = "application/json"
            return response
        return None  # anything else: the websocket handshake

    # ------------------------------------------------------------------ websocket

    async def _answer(self, ws: ServerConnection, closed: asyncio.Future, client, message) -> Any:
        """One message → the reply to send (bytes or an error text); None if the client left."""
        try:
            request = self.engine.parse(client, wire.unpackb(message))
        except (RequestError, wire.WireError) as e:
            return f"bad request: {e}"
        if request is None:
            return wire.packb({"reset": True})
        future = self.batcher.submit(request)
        await asyncio.wait({future, closed}, return_when=asyncio.FIRST_COMPLETED)
        if not future.done():  # the client disconnected mid-request: drop its request
            future.cancel()
            return None
        try:
            result = future.result()
        except ShuttingDown as e:
            return f"unavailable: {e}"
        except Exception as e:  # noqa: BLE001 - the policy failed on this input; others go on
            log.warning("client %d: policy call failed: %r", client.client_id, e)
            return f"server error: the policy call failed on this observation ({type(e).__name__}: {e})"
        client.state = result.state
        client.calls += 1
        return {
            "actions": result.actions,
            "server_timing": {
                "infer_ms": result.infer_ms,
                "queue_ms": result.queue_ms,
                "batch_size": result.batch_size,
            },
        }

    async def _handle(self, ws: ServerConnection) -> None:
        if self._stopping:
            await ws.close(1001, "server shutting down")
            return
        client = self.engine.new_client()
        self.sessions[client.client_id] = client
        closed = asyncio.ensure_future(ws.wait_closed())
        log.info("client %d connected from %s", client.client_id, ws.remote_address)
        try:
            await ws.send(wire.packb(self.metadata))
            prev_total_ms = None
            async for message in ws:
                t0 = time.monotonic()
                self._busy += 1
                try:
                    reply = await self._answer(ws, closed, client, message)
                    if reply is None:
                        break
                    if isinstance(reply, dict):
                        if prev_total_ms is not None:
                            reply["server_timing"]["prev_total_ms"] = prev_total_ms
                        reply = wire.packb(reply)
                    await ws.send(reply)
                finally:
                    self._busy -= 1
                prev_total_ms = (time.monotonic() - t0) * 1e3
        except ConnectionClosed:
            pass
        finally:
            closed.cancel()
            self.sessions.pop(client.client_id, None)  # no state outlives the connection
            log.info("client %d disconnected", client.client_id)

    # ------------------------------------------------------------------ lifecycle

    async def serve(self, stop: asyncio.Event, ready: asyncio.Event | None = None) -> None:
        """Serves until ``stop`` is set, then shuts down gracefully (module docstring)."""
        batching = asyncio.create_task(self.batcher.run())
        async with serve(
            self._handle,
            self.host,
            self.port,
            process_request=self._process_request,
            max_size=self.max_message_bytes,
            compression=None,
        ) as server:
            self.port = server.sockets[0].getsockname()[1]
            log.info("serving on ws://%s:%d (health: %s)", self.host, self.port, HEALTH_PATH)
            print(f"falcon_jax.serve: listening on ws://{self.host}:{self.port}", flush=True)
            if ready is not None:
                ready.set()
            await stop.wait()
            log.info("shutting down")
            self._stopping = True
            server.server.close()  # no new TCP connections
            self.batcher.shutdown()
            await batching  # the batch in flight is answered
            loop = asyncio.get_running_loop()
            deadline = loop.time() + DRAIN_TIMEOUT_S
            while self._busy and loop.time() < deadline:  # handlers send those answers
                await asyncio.sleep(0.01)
            server.close(close_connections=True)  # 1001 going away to every client
            await server.wait_closed()
        print("falcon_jax.serve: stopped", flush=True)


def run_server(server: PolicyServer) -> None:
    """Runs ``server`` in a fresh event loop until SIGINT / SIGTERM."""

    async def main():
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        await server.serve(stop)

    asyncio.run(main())

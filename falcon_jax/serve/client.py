"""A minimal client of the policy server (same wire format as ``openpi_client``).

    from falcon_jax.serve.client import PolicyClient

    with PolicyClient("ws://gpu-box:8000") as policy:
        policy.reset()                                   # new episode
        out = policy.infer({"image": rgb, "instruction": "open the drawer"})
        actions = out["actions"]                         # (k, 7): execute them in order

One client is one environment (robot, simulated world): the server keeps its history and
ensembling state until :meth:`reset`, a changed instruction, or the connection closes.
"""

from __future__ import annotations

from typing import Any

from websockets.sync.client import connect

from falcon_jax.serve import wire


class ServerError(RuntimeError):
    """The server answered a request with an error (the text names the problem)."""


class PolicyClient:
    """Blocking websocket client.

    Args:
      uri: ``ws://host:port``.
      timeout_s: how long connecting and each reply may take.
    """

    def __init__(self, uri: str, *, timeout_s: float = 60.0):
        if not uri.startswith(("ws://", "wss://")):
            raise ValueError(f"server address must start with ws:// or wss://, got {uri!r}")
        self.uri = uri
        self.timeout_s = float(timeout_s)
        # legacy=True: the connection itself (closed by close()), not a context manager
        self._ws = connect(
            uri, compression=None, max_size=None, open_timeout=timeout_s, legacy=True
        )
        self.metadata: dict = wire.unpackb(self._ws.recv(timeout=timeout_s))

    def send(self, message: dict) -> None:
        """Sends one message without waiting; :meth:`receive` returns its answer. (Sending to
        many clients first, then receiving, lets the server batch them.)"""
        self._ws.send(wire.packb(message))

    def receive(self) -> dict:
        """The answer to the oldest unanswered :meth:`send`; :class:`ServerError` on an error."""
        reply = self._ws.recv(timeout=self.timeout_s)
        if isinstance(reply, str):
            raise ServerError(reply)
        return wire.unpackb(reply)

    def _roundtrip(self, message: dict) -> dict:
        self.send(message)
        return self.receive()

    def infer(self, observation: dict[str, Any]) -> dict:
        """One environment's observation (unbatched arrays + ``"instruction"``) →
        ``{"actions": (k, 7) float32, "server_timing": {...}}``; :class:`ServerError` on a bad input."""
        return self._roundtrip(observation)

    def reset(self) -> None:
        """Starts a new episode: the server forgets this client's history."""
        reply = self._roundtrip({"reset": True})
        if reply != {"reset": True}:
            raise ServerError(f"unexpected answer to a reset: {reply!r}")

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

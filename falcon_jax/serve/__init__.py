"""Serving a FALCON policy over openpi's websocket protocol (docs/serving.md).

``python -m falcon_jax.serve --checkpoint DIR`` starts :class:`~falcon_jax.serve.server.PolicyServer`;
:class:`~falcon_jax.serve.client.PolicyClient` (or openpi's ``WebsocketClientPolicy``) drives it;
:mod:`falcon_jax.serve.remote_eval` runs the MJX closed-loop evaluation against a server.
"""

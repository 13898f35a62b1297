"""Benchmark adapters: a SimplerEnv or CALVIN observation → the policy's inputs, and the policy's
output → the benchmark's action, as the official FALCON evaluation wrappers do it.

``simpler.SimplerAdapter`` (Google robot / WidowX) and ``calvin.CalvinAdapter`` each have
``observation(raw) → (obs, instruction)``, ``action(policy_output) → benchmark action``,
``reset()``, ``execution_config()`` (how the policy must execute its chunks) and
``check_policy(policy)``; ``common.AdaptedPolicy(adapter, policy)`` joins one to an injected
policy. The simulators are imported only by the modules' command lines
(``python -m falcon_jax.policy.adapters.simpler`` / ``.calvin``).

Import the classes from their modules (this package imports none of them, so ``python -m``
runs each module once).
"""

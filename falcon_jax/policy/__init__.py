"""Serving FALCON: the policy wrapper (checkpoint → executable actions) and closed-loop evaluation."""

from falcon_jax.policy.executor import ExecutionConfig
from falcon_jax.policy.policy import FalconPolicy, PolicyState

__all__ = ["ExecutionConfig", "FalconPolicy", "PolicyState"]

"""Fusion of the spatial feature into the action feature: element-wise add (the paper's choice)
vs FiLM vs cross-attention vs spatial tokens injected into the VLM.

The variants that exist in falcon_jax.models.head today are the arms. Missing, and to be added as
arms once the head has them (the paper's definitions):
  - FiLM with the paper's gate (the current "film" has none);
  - cross-attention with key / value = the pooled spatial feature (the current
    "cross_attention" attends over all spatial tokens; it stays as an extra arm).
"""

from ml_collections import ConfigDict

from falcon_jax.experiments import suite
from falcon_jax.experiments.spec import at

FUSIONS = ("add", "film", "cross_attention", "vlm_tokens")


def get_config() -> ConfigDict:
    c = ConfigDict()
    c.name = "fusion"
    c.claim = "Element-wise addition fuses at least as well as FiLM, cross-attention or VLM tokens."
    c.base = "demo"
    c.sizes = suite.sizes()
    c.common = {}
    c.eval = dict(suite.EVAL, variations=list(suite.SPATIAL_AXES))
    c.measure = "success"
    c.arms = [dict(name=f, overrides=at("model.head.fusion", f)) for f in FUSIONS]
    return c

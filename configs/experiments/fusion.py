"""Fusion of the spatial feature into the action feature: element-wise add (the paper's choice)
vs gated FiLM vs cross-attention (query = action feature, key / value = the pooled spatial
feature) vs spatial tokens injected into the VLM, plus the all-token cross-attention as an extra
arm. The arms are the variants registered in falcon_jax.models.head.fusion (docs/model.md).
"""

from ml_collections import ConfigDict

from falcon_jax.experiments import suite
from falcon_jax.experiments.spec import at

FUSIONS = ("add", "film", "cross_attention", "cross_attention_tokens", "vlm_tokens")


def get_config() -> ConfigDict:
    c = suite.experiment(
        "fusion",
        "Element-wise addition fuses at least as well as FiLM, cross-attention or VLM tokens.",
        variations=list(suite.SPATIAL_AXES),
    )
    c.arms = [dict(name=f, overrides=at("model.head.fusion", f)) for f in FUSIONS]
    c.comparisons = [[f, FUSIONS[0]] for f in FUSIONS[1:]]  # each against the paper's add
    return c

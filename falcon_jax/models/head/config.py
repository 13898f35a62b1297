"""Hyper-parameters of the Spatial-Enhanced Action Head."""

from __future__ import annotations

import dataclasses
from typing import Any

from falcon_jax.models.head import fusion as fusion_registry
from falcon_jax.tree import FromDict

PREDICTORS = ("mlp", "lstm")
POOLINGS = ("max", "mean")


@dataclasses.dataclass(frozen=True)
class HeadConfig(FromDict):
    """Spatial-Enhanced Action Head (official ``FCDecoder_ESM`` / ``LSTMDecoder_ESM``).

    Attributes:
      feature_dim: width D of the VLM action feature (2048 for Kosmos-2).
      spatial_dim: width Ds of the ESM spatial tokens (2048 = 2 x ESM width).
      chunk: actions predicted per step (official ``fwd_pred_next_n``, C).
      arm_dim: arm action dims (6-DoF delta pose); the gripper adds one logit per step.
      predictor: "mlp" (official FC decoder, window 1) or "lstm" (history window H).
      hidden_size: FC decoder output width / LSTM hidden width (official 1024).
      lstm_layers: number of stacked LSTM layers (official 4).
      window: history length H of the LSTM (official 16 on CALVIN); the inference path re-runs the
        last ``window`` steps once the history is longer (behaviour 14).
      use_spatial: False builds the Kosmos-VLA-2D head (no ESM branch, no adapter).
      fusion: a variant of the fusion registry (``falcon_jax.models.head.fusion.FUSIONS``): "add"
        (paper/official), "film", "cross_attention", "cross_attention_tokens" or "vlm_tokens"
        (spatial tokens go into the VLM sequence instead of the head); see docs/model.md.
      pooling: "max" over the spatial tokens (official FC head, paper) or "mean" (official LSTM head,
        B3). ``None`` picks the official choice for the predictor.
      adapter_widths: hidden widths of the adapter (official 512, 1024).
      mlp_head_widths: trunk widths of the action / gripper MLP heads (official 1024, 512, 256).
      fc_mlp_width: first width of the FC decoder's ``mlp`` (official D/2 = 1024); 0 = D // 2.
      cross_attention_heads: heads of the cross-attention fusions.
      vlm_tokens: number K of spatial tokens injected into the VLM sequence by "vlm_tokens" fusion.
      dtype / param_dtype: compute / storage dtypes.
    """

    feature_dim: int = 2048
    spatial_dim: int = 2048
    chunk: int = 5
    arm_dim: int = 6
    predictor: str = "mlp"
    hidden_size: int = 1024
    lstm_layers: int = 4
    window: int = 1
    use_spatial: bool = True
    fusion: str = "add"
    pooling: Any = None
    adapter_widths: tuple = (512, 1024)
    mlp_head_widths: tuple = (1024, 512, 256)
    fc_mlp_width: int = 0
    cross_attention_heads: int = 8
    vlm_tokens: int = 16
    dtype: str = "float32"
    param_dtype: str = "float32"

    def __post_init__(self):
        if self.predictor not in PREDICTORS:
            raise ValueError(f"head.predictor must be one of {PREDICTORS}, got {self.predictor!r}")
        fusion = fusion_registry.variant(self.fusion, "head.fusion")
        if self.pooling is not None and self.pooling not in POOLINGS:
            raise ValueError(
                f"head.pooling must be one of {POOLINGS} or None, got {self.pooling!r}"
            )
        if self.chunk < 1 or self.window < 1:
            raise ValueError(
                f"head.chunk and head.window must be >= 1, got {self.chunk}, {self.window}"
            )
        if self.predictor == "mlp" and self.window != 1:
            raise ValueError(
                "the MLP predictor sees one step (window 1); use predictor='lstm' for history"
            )
        if len(self.adapter_widths) != 2:
            raise ValueError(f"head.adapter_widths must have 2 entries, got {self.adapter_widths}")
        if len(self.mlp_head_widths) != 3:
            raise ValueError(
                f"head.mlp_head_widths must have 3 entries, got {self.mlp_head_widths}"
            )
        if fusion.check is not None:
            fusion.check(self)
        object.__setattr__(self, "adapter_widths", tuple(self.adapter_widths))
        object.__setattr__(self, "mlp_head_widths", tuple(self.mlp_head_widths))

    @property
    def spatial_pooling(self) -> str:
        if self.pooling is not None:
            return self.pooling
        return "mean" if self.predictor == "lstm" else "max"

    @property
    def fusion_variant(self) -> fusion_registry.FusionVariant:
        """The registry entry of ``fusion``."""
        return fusion_registry.variant(self.fusion)

    @property
    def fc_width(self) -> int:
        return self.fc_mlp_width or self.feature_dim // 2

    @classmethod
    def full(cls, **overrides) -> HeadConfig:
        """Official sizes (Kosmos-2 D = 2048, ESM Ds = 2048, FC decoder, chunk 5)."""
        return cls(**overrides)

    @classmethod
    def calvin(cls, **overrides) -> HeadConfig:
        """The paper's CALVIN head: LSTM, history 16, chunk 10, mean pooling (official)."""
        kw = dict(predictor="lstm", window=16, chunk=10, hidden_size=1024, lstm_layers=4)
        kw.update(overrides)
        return cls(**kw)

    @classmethod
    def tiny(cls, **overrides) -> HeadConfig:
        """The head of the fixture-size VLM and ESM (the ``fixture`` row of
        falcon_jax.models.sizes); ``overrides``: any field."""
        # falcon_jax.models.sizes imports this module: imported here, not at the top
        from falcon_jax.models.sizes import model_configs

        return model_configs("fixture", head=overrides)[2]

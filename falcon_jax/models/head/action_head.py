"""The Spatial-Enhanced Action Head (official ``FCDecoder_ESM`` / ``LSTMDecoder_ESM``).

``action feature (B, T, D)`` + ``spatial tokens (B, T, P, Ds)`` → pooled spatial feature
(B, T, Ds) → adapter → fusion (a variant of the registry ``head/fusion.py``, which also decides
what the adapter sees) → predictor (FC decoder or stacked LSTM) → ``arm`` (B, T, C, 6) after
tanh and ``gripper`` logits (B, T, C, 1). With ``use_spatial=False`` this is the Kosmos-VLA-2D head
(official ``FCDecoder`` / ``LSTMDecoder``, the same predictor and heads without the spatial branch),
so a 2D checkpoint's predictor loads into FALCON by name, as in the paper's recipe.
"""

from __future__ import annotations

import flax.linen as nn
import jax

from falcon_jax.models.head import fusion as fusion_registry
from falcon_jax.models.head.adapter import SpatialAdapter
from falcon_jax.models.head.config import HeadConfig
from falcon_jax.models.head.predictors import FCDecoder, MLPHead, StackedLSTM


class SpatialActionHead(nn.Module):
    """See module docstring. Call, or use the methods ``fuse``, ``predict``, ``vlm_tokens``."""

    config: HeadConfig

    def setup(self):
        c = self.config
        kw = dict(dtype=c.dtype, param_dtype=c.param_dtype)
        if c.use_spatial:
            v = c.fusion_variant
            self.spatial_injector = SpatialAdapter(
                c.feature_dim, c.adapter_widths, zero_init_output=v.adapter_zero_init, **kw
            )
            if v.module is not None:  # its parameters: head/fusion/ (component "fusion")
                setattr(self, fusion_registry.PARAM_SCOPE, v.module(c))
        if c.predictor == "mlp":
            self.mlp = FCDecoder(c.hidden_size, c.fc_width, **kw)
        else:
            self.rnn = StackedLSTM(c.hidden_size, c.lstm_layers, **kw)
        self.actions = MLPHead(c.arm_dim * c.chunk, c.mlp_head_widths, activation="tanh", **kw)
        self.gripper = MLPHead(c.chunk, c.mlp_head_widths, activation=None, **kw)

    # ------------------------------------------------------------------ pieces

    def vlm_tokens(self, spatial_tokens: jax.Array) -> jax.Array:
        """A fusion that feeds the VLM: (B, T, P, Ds) → (B, T, K, D) adapted tokens for its sequence."""
        c = self.config
        if not (c.use_spatial and c.fusion_variant.feeds_vlm):
            raise ValueError(
                f"vlm_tokens() is only defined for a fusion that feeds the VLM, not {c.fusion!r}"
            )
        select = fusion_registry.ADAPTER_INPUTS[c.fusion_variant.adapter_input].select
        return self.spatial_injector(select(spatial_tokens, c))

    def fuse(self, action_feature: jax.Array, spatial_tokens: jax.Array | None) -> dict:
        """(B, T, D), (B, T, P, Ds) → {'fused' (B, T, D), 'spatial_feat' (B, T, Ds) for a pooled
        adapter input, 'spatial_feat_adapted'}."""
        c = self.config
        if not c.use_spatial or c.fusion_variant.module is None:
            return {"fused": action_feature}
        if spatial_tokens is None:
            raise ValueError(
                "this head fuses spatial tokens (use_spatial=True) but none were given"
            )
        _check_pair(action_feature, spatial_tokens, c)
        adapter_input = fusion_registry.ADAPTER_INPUTS[c.fusion_variant.adapter_input]
        selected = adapter_input.select(spatial_tokens, c)
        adapted = self.spatial_injector(selected)
        out = {"spatial_feat_adapted": adapted}
        if adapter_input.pooled:
            out["spatial_feat"] = selected
        out["fused"] = getattr(self, fusion_registry.PARAM_SCOPE)(action_feature, adapted)
        return out

    def predict(self, fused: jax.Array, state: tuple | None = None) -> dict:
        """(B, T, D) fused features → arm (B, T, C, 6), gripper (B, T, C, 1) [+ LSTM state]."""
        c = self.config
        b, t, _ = fused.shape
        out = {}
        if c.predictor == "mlp":
            hidden = self.mlp(fused)
            out["mlp_out"] = hidden
        else:
            hidden, new_state = self.rnn(fused, state)
            out["rnn_out"] = hidden
            out["state"] = new_state
        # The 6·C vector is chunk-major ([a_0 (6), a_1 (6), ...]), as the official rearrange.
        out["arm"] = self.actions(hidden).reshape(b, t, c.chunk, c.arm_dim)
        out["gripper"] = self.gripper(hidden).reshape(b, t, c.chunk, 1)
        return out

    def __call__(
        self,
        action_feature: jax.Array,
        spatial_tokens: jax.Array | None = None,
        state: tuple | None = None,
    ) -> dict:
        """Full head. Returns the dict of ``fuse`` and ``predict`` merged."""
        if action_feature.ndim != 3 or action_feature.shape[-1] != self.config.feature_dim:
            raise ValueError(
                f"action_feature: expected (B, T, {self.config.feature_dim}), got {action_feature.shape}"
            )
        if (
            self.is_initializing()
            and self.config.use_spatial
            and self.config.fusion_variant.feeds_vlm
            and spatial_tokens is not None
        ):
            self.vlm_tokens(spatial_tokens)  # create the adapter's parameters
        out = self.fuse(action_feature, spatial_tokens)
        out.update(self.predict(out["fused"], state))
        return out


def _check_pair(action_feature, spatial_tokens, c: HeadConfig):
    if spatial_tokens.ndim != 4 or spatial_tokens.shape[-1] != c.spatial_dim:
        raise ValueError(
            f"spatial_tokens: expected (B, T, P, {c.spatial_dim}), got {spatial_tokens.shape}"
        )
    if spatial_tokens.shape[:2] != action_feature.shape[:2]:
        raise ValueError(
            f"spatial_tokens (B, T) = {spatial_tokens.shape[:2]} does not match action_feature "
            f"(B, T) = {action_feature.shape[:2]}"
        )

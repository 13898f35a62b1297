"""Official action heads (``act_head.*`` of a VLA checkpoint) → :class:`SpatialActionHead` params.

Handles ``FCDecoder_ESM`` / ``LSTMDecoder_ESM`` and their 2D counterparts (``FCDecoder`` /
``LSTMDecoder``, no ``spatial_injector``). The ESM inside the head (``vggt_net.*``) is converted by
:mod:`falcon_jax.convert.esm`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from falcon_jax.convert.common import StateDict, layer_norm, linear
from falcon_jax.models.head import fusion
from falcon_jax.models.head.config import HeadConfig

_ADAPTER = [
    ("proj0_0", "proj0.0"),
    ("adapter_0", "adapter.0"),
    ("adapter_3", "adapter.3"),
    ("proj1_0", "proj1.0"),
]
_ADAPTER_LN = [("proj0_1", "proj0.1"), ("adapter_2", "adapter.2")]


def head_config_from_official(
    hyperparameters: Mapping[str, Any], shapes: Mapping[str, tuple], **overrides
) -> HeadConfig:
    """Builds a HeadConfig from an official head's constructor arguments and tensor shapes.

    The official code hard-codes the adapter / MLP widths (512/1024, 1024/512/256) and the ESM
    width (2048); reading them from the tensors makes the shrunk fixture heads load too.

    Args:
      hyperparameters: ``FCDecoder_ESM`` / ``LSTMDecoder_ESM`` arguments (``in_features``,
        ``hidden_size``, ``fwd_pred_next_n``, ``window_size``, ``num_layers``, ...).
      shapes: ``{official key: shape}`` of the head's tensors (without the ``act_head.`` prefix).
    """
    hp = dict(hyperparameters)
    lstm = any(k.startswith("rnn.") for k in shapes)
    spatial = any(k.startswith("spatial_injector.") for k in shapes)
    feature_dim = int(hp.get("in_features", 2048))
    kw: dict = dict(
        feature_dim=feature_dim,
        chunk=int(hp.get("fwd_pred_next_n", 1)),
        predictor="lstm" if lstm else "mlp",
        hidden_size=int(hp.get("hidden_size", 1024)),
        use_spatial=spatial,
        mlp_head_widths=tuple(int(shapes[f"actions.mlp.{i}.weight"][0]) for i in (0, 2, 4)),
    )
    if int(hp.get("latent", 1)) != 1:
        raise ValueError(f"only latent=1 action tokens are supported, got latent={hp['latent']}")
    if lstm:
        kw["lstm_layers"] = int(hp.get("num_layers", 4))
        kw["window"] = int(hp.get("window_size", 1))
    else:
        width = int(shapes["mlp.0.weight"][0])
        kw["fc_mlp_width"] = 0 if width == feature_dim // 2 else width  # 0 = the official D / 2
    if spatial:
        kw["spatial_dim"] = int(shapes["spatial_injector.proj0.0.weight"][1])
        kw["adapter_widths"] = (
            int(shapes["spatial_injector.proj0.0.weight"][0]),
            int(shapes["spatial_injector.adapter.0.weight"][0]),
        )
    kw.update(overrides)
    return HeadConfig(**kw)


def convert_head(sd: StateDict, config: HeadConfig) -> dict:
    """Consumes the head keys of ``sd`` (relative to its prefix) and returns the Flax param tree."""
    c = config
    out: dict = {}
    if c.use_spatial:
        if not c.fusion_variant.official:
            official = " / ".join(map(repr, fusion.official_names()))
            raise ValueError(
                f"official checkpoints use {official} fusion; config asks for {c.fusion!r}"
            )
        inj = sd.scoped("spatial_injector.")
        tree = {ours: linear(inj, theirs) for ours, theirs in _ADAPTER}
        tree.update({ours: layer_norm(inj, theirs) for ours, theirs in _ADAPTER_LN})
        out["spatial_injector"] = tree
    if c.predictor == "mlp":
        out["mlp"] = {"mlp_0": linear(sd, "mlp.0"), "mlp_2": linear(sd, "mlp.2")}
    else:
        rnn = {}
        for k in range(c.lstm_layers):
            w_ih = sd.take(f"rnn.weight_ih_l{k}")
            w_hh = sd.take(f"rnn.weight_hh_l{k}", (4 * c.hidden_size, c.hidden_size))
            if w_ih.shape[0] != 4 * c.hidden_size:
                raise ValueError(
                    f"rnn.weight_ih_l{k}: expected {4 * c.hidden_size} rows, got {w_ih.shape}"
                )
            bias = sd.take(f"rnn.bias_ih_l{k}", (4 * c.hidden_size,)) + sd.take(
                f"rnn.bias_hh_l{k}", (4 * c.hidden_size,)
            )
            rnn[f"layer_{k}"] = {"w_ih": w_ih.T.copy(), "w_hh": w_hh.T.copy(), "bias": bias}
        out["rnn"] = rnn
    for name in ("actions", "gripper"):
        out[name] = {f"mlp_{i}": linear(sd, f"{name}.mlp.{i}") for i in (0, 2, 4, 6)}
    return out


def official_head_shapes(config: HeadConfig) -> dict[str, tuple]:
    """``{official key: PyTorch shape}`` of a head of this config (relative to ``act_head.``)."""
    c = config
    shapes: dict[str, tuple] = {}

    def linear(name, fan_in, fan_out):
        shapes[f"{name}.weight"] = (fan_out, fan_in)
        shapes[f"{name}.bias"] = (fan_out,)

    if c.use_spatial:
        w0, w1 = c.adapter_widths
        linear("spatial_injector.proj0.0", c.spatial_dim, w0)
        shapes["spatial_injector.proj0.1.weight"] = shapes["spatial_injector.proj0.1.bias"] = (w0,)
        linear("spatial_injector.adapter.0", w0, w1)
        shapes["spatial_injector.adapter.2.weight"] = shapes["spatial_injector.adapter.2.bias"] = (
            w1,
        )
        linear("spatial_injector.adapter.3", w1, w1)
        linear("spatial_injector.proj1.0", w1, c.feature_dim)
    if c.predictor == "mlp":
        linear("mlp.0", c.feature_dim, c.fc_width)
        linear("mlp.2", c.fc_width, c.hidden_size)
    else:
        for k in range(c.lstm_layers):
            shapes[f"rnn.weight_ih_l{k}"] = (
                4 * c.hidden_size,
                c.feature_dim if k == 0 else c.hidden_size,
            )
            shapes[f"rnn.weight_hh_l{k}"] = (4 * c.hidden_size, c.hidden_size)
            shapes[f"rnn.bias_ih_l{k}"] = shapes[f"rnn.bias_hh_l{k}"] = (4 * c.hidden_size,)
    widths = (c.hidden_size,) + tuple(c.mlp_head_widths)
    for name, out in (("actions", c.arm_dim * c.chunk), ("gripper", c.chunk)):
        for i in range(3):
            linear(f"{name}.mlp.{2 * i}", widths[i], widths[i + 1])
        linear(f"{name}.mlp.6", widths[3], out)
    return shapes

"""Analytic FLOP / parameter model of FALCON: per-component forward cost and training-step FLOPs.

Used for MFU (the trainer's ``model_flops_per_step``: XLA's ``cost_analysis()`` counts each
``nn.scan`` body once, i.e. one layer of 24) and for the benchmarks' roofline floors
(``benchmarks/common.py``). It counts what matters at the real sizes:

- ``linear``: FLOPs of every matmul / convolution that has parameters (2·m·n·k), and
- ``attention``: FLOPs of the QKᵀ and AV products (4·Tq·Tk·width per layer and sequence, causal
  attention counted in full, as XLA executes it);

LayerNorms, activations, softmax, RoPE and gathers are left out (a few percent at full size;
``tests/test_benchmarks.py`` checks the totals against XLA's own count on one-layer models).
``Cost.params`` are the parameters a call actually reads: the ESM camera / depth / point heads
(skipped on the policy path) and the rows of the 65 k-token embedding table that are not looked up
are excluded.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from collections.abc import Mapping
from typing import Any


@dataclasses.dataclass(frozen=True)
class Cost:
    """FLOPs and parameters of one component for one call.

    Attributes:
      linear: matmul / convolution FLOPs of parametrised layers (2·m·n·k).
      attention: FLOPs of the QKᵀ and AV products.
      params: parameters the call reads (weight bytes = params × bytes per parameter).
      recompute: FLOPs a backward pass recomputes when the component's blocks are rematerialised
        (what the backward needs again: every matmul of a block except the second MLP projection,
        whose output only feeds the residual sum, so XLA drops it).
    """

    linear: float = 0.0
    attention: float = 0.0
    params: int = 0
    recompute: float = 0.0

    @property
    def flops(self) -> float:
        return self.linear + self.attention

    def __add__(self, other: Cost) -> Cost:
        return Cost(
            self.linear + other.linear,
            self.attention + other.attention,
            self.params + other.params,
            self.recompute + other.recompute,
        )


def _transformer(
    seqs: float, seq_len: int, width: int, mlp: int, layers: int, *, kv_len: int | None = None
) -> tuple[float, float]:
    """(linear, attention) FLOPs of ``layers`` pre-norm blocks (qkv + out projections, 2-layer MLP)."""
    tokens = seqs * seq_len
    kv = seq_len if kv_len is None else kv_len
    linear = 2.0 * tokens * (4 * width * width + 2 * width * mlp) * layers
    attention = 4.0 * seqs * seq_len * kv * width * layers
    return linear, attention


def _remat_share(width: int, mlp: int) -> float:
    """Share of a block's linear FLOPs a rematerialised backward recomputes: everything but the
    second MLP projection (whose output only feeds the residual sum)."""
    return (4 * width * width + width * mlp) / (4 * width * width + 2 * width * mlp)


# Parameter path prefixes → cost-model component, first match wins (more specific prefixes first).
COMPONENT_PREFIXES = (
    ("vlm/vision_model/", "clip_vision"),
    ("vlm/image_to_text_projection/", "connector"),
    ("vlm/text_model/embed_tokens/", "embedding_table"),
    ("vlm/text_model/", "text_decoder"),
    ("esm/aggregator/patch_embed/", "dino"),
    ("esm/aggregator/depth_patch_embed/", "depth_embed"),
    ("esm/aggregator/pose_embedding/", "pose_embed"),
    ("esm/aggregator/", "aggregator"),
    ("esm/", "esm_heads"),  # camera / depth / point heads: never on the policy / stage 1–2 path
    ("head/spatial_injector/", "adapter"),
    ("head/cross_attn/", "adapter"),
    ("head/", "predictor"),
    ("action_token", "predictor"),
)


def param_groups(abstract_params: Any) -> dict[str, int]:
    """Parameter counts of the components the cost model knows, from the real parameter tree."""
    from falcon_jax.train.paths import leaves_with_paths

    def component(path: str) -> str:
        for prefix, name in COMPONENT_PREFIXES:  # "x/" matches the subtree, "x" the leaf itself
            if path == prefix or (prefix.endswith("/") and path.startswith(prefix)):
                return name
        raise ValueError(f"cost model: parameter {path!r} belongs to no known component")

    groups: dict[str, int] = {}
    for path, leaf in leaves_with_paths(abstract_params):
        name = component(path)
        groups[name] = groups.get(name, 0) + math.prod(leaf.shape)
    return groups


def falcon_forward_cost(
    mc,
    *,
    batch: int,
    window: int,
    text_len: int,
    vlm_frames: int | None = None,
    depth: bool = False,
    camera: bool = False,
    abstract_params: Any = None,
    with_params: bool = True,
    dino_frames: int | None = None,
) -> dict[str, Cost]:
    """Per-component :class:`Cost` of one FALCON forward pass.

    Args:
      mc: the :class:`~falcon_jax.models.falcon.FalconConfig`.
      batch: B samples.
      window: T history frames: the ESM sees T frames jointly per sample and the head runs over T
        steps.
      text_len: L padded instruction tokens.
      vlm_frames: frames per sample the VLM encodes (training: T; the policy: 1, the other T − 1
        action features are cached). Default T.
      dino_frames: frames per sample the ESM's DINOv2 patch embed runs on (a policy caching the
        per-frame tokens: 1). Default T.
      depth / camera: the ESM gets depth / pose conditioning.
      abstract_params: the parameter tree (``falcon_jax.summary.abstract_params(mc)``); computed
        when omitted.
      with_params: count parameters at all (False: FLOPs only, no parameter tree traced).
    """
    from falcon_jax.summary import abstract_params as _abstract

    if with_params:
        params = param_groups(abstract_params if abstract_params is not None else _abstract(mc))
    else:
        params = collections.defaultdict(int)
    vf = window if vlm_frames is None else vlm_frames
    vlm, v, t = mc.vlm, mc.vlm.vision, mc.vlm.text
    views = 2 if mc.use_wrist else 1
    n_seq = batch * vf
    n_img = n_seq * views
    q = vlm.latent_query_num
    tv = v.num_patches + 1
    d = t.width
    out: dict[str, Cost] = {}

    lin, att = _transformer(n_img, tv, v.width, v.mlp_dim, v.layers)
    recompute = lin * _remat_share(v.width, v.mlp_dim) + att
    lin += 2.0 * n_img * v.num_patches * (v.patch_size**2 * v.num_channels) * v.width
    out["clip_vision"] = Cost(lin, att, params["clip_vision"], recompute)

    lin = n_img * (2.0 * tv * v.width * d + 2.0 * q * d * d * 2 + 2.0 * (tv + q) * d * d * 2)
    att = n_img * 4.0 * q * (tv + q) * d
    out["connector"] = Cost(lin, att, params["connector"])

    # [BOS .. text .. EOS] + image blocks + injected spatial tokens + ACT
    seq = text_len + q * views + mc.extra_vlm_tokens + 1
    lin, att = _transformer(n_seq, seq, d, t.ffn_dim, t.layers)
    # Only the looked-up rows of the embedding table are read.
    rows = min(t.vocab_size, n_seq * text_len)
    out["text_decoder"] = Cost(
        lin, att, params["text_decoder"] + rows * d, lin * _remat_share(d, t.ffn_dim) + att
    )

    head = mc.head
    steps = batch * window
    if mc.esm is not None:
        e = mc.esm
        p = e.patch_size
        grid = (mc.image_size // p) ** 2
        frames = batch * window
        dino_n = batch * (window if dino_frames is None else dino_frames)
        td = 1 + e.dino_num_register_tokens + grid
        lin, att = _transformer(
            dino_n, td, e.embed_dim, int(e.embed_dim * e.dino_mlp_ratio), e.dino_depth
        )
        lin += 2.0 * dino_n * grid * (p * p * 3) * e.embed_dim
        out["dino"] = Cost(lin, att, params["dino"])

        ta = e.num_special_tokens + grid
        mlp = int(e.embed_dim * e.mlp_ratio)
        lin_f, att_f = _transformer(frames, ta, e.embed_dim, mlp, e.depth)
        lin_g, att_g = _transformer(batch, window * ta, e.embed_dim, mlp, e.depth)
        agg = Cost(lin_f + lin_g, att_f + att_g, params["aggregator"])
        if depth:
            agg = agg + Cost(
                2.0 * frames * grid * (p * p * 2) * e.embed_dim, 0.0, params.get("depth_embed", 0)
            )
        if camera:
            agg = agg + Cost(
                2.0 * frames * e.pose_dim * e.embed_dim, 0.0, params.get("pose_embed", 0)
            )
        out["aggregator"] = agg

        w0, w1 = head.adapter_widths
        ds = head.spatial_dim
        if head.fusion == "cross_attention":
            ntok = steps * grid
            adapter_out = head.feature_dim
        elif head.fusion == "vlm_tokens":
            ntok = batch * head.vlm_tokens  # the policy injects the newest frame's tokens only
            adapter_out = head.feature_dim
        else:
            ntok = steps
            adapter_out = 2 * head.feature_dim if head.fusion == "film" else head.feature_dim
        lin = 2.0 * ntok * (ds * w0 + w0 * w1 + w1 * w1 + w1 * adapter_out)
        att = 0.0
        if head.fusion == "cross_attention":
            lin += 2.0 * steps * head.feature_dim**2 * 2 + 2.0 * ntok * head.feature_dim**2 * 2
            att = 4.0 * steps * grid * head.feature_dim
        out["adapter"] = Cost(lin, att, params.get("adapter", 0))

    hidden = head.hidden_size
    if head.predictor == "mlp":
        lin = 2.0 * steps * (head.feature_dim * head.fc_width + head.fc_width * hidden)
    else:
        lin = 0.0
        for k in range(head.lstm_layers):
            inp = head.feature_dim if k == 0 else hidden
            lin += 2.0 * steps * (inp + hidden) * 4 * hidden
    a, b_, c_ = head.mlp_head_widths
    trunk = hidden * a + a * b_ + b_ * c_
    lin += 2.0 * steps * ((trunk + c_ * head.arm_dim * head.chunk) + (trunk + c_ * head.chunk))
    out["predictor"] = Cost(lin, 0.0, params["predictor"])
    return out


def total(costs: Mapping[str, Cost]) -> Cost:
    acc = Cost()
    for c in costs.values():
        acc = acc + c
    return acc


# Which components a stage trains ("trainable") and which only pass gradients back ("grad").
def stage_gradient_paths(
    kind: str, *, train_vision: bool = True, train_action_token: bool = True
) -> dict:
    """{'trainable': set, 'grad': set} of components for a FALCON stage kind.

    stage2 trains the VLM and the adapter; the loss reaches them through the frozen predictor.
    stage1 trains the adapter and the action token; the action token's gradient flows back through
    the whole (frozen) text decoder. The ESM is frozen (and stop-gradient) in both.
    """
    if kind == "stage2":
        trainable = {"connector", "text_decoder", "adapter"} | (
            {"clip_vision"} if train_vision else set()
        )
        return {"trainable": trainable, "grad": trainable | {"predictor"}}
    if kind == "stage1":
        grad = {"adapter", "predictor"} | ({"text_decoder"} if train_action_token else set())
        return {"trainable": {"adapter"}, "grad": grad}
    if kind == "vla_2d":
        trainable = {"clip_vision", "connector", "text_decoder", "predictor"}
        return {"trainable": trainable, "grad": trainable}
    raise ValueError(f"stage kind must be 'stage1', 'stage2' or 'vla_2d', got {kind!r}")


def train_step_flops(
    costs: Mapping[str, Cost],
    kind: str,
    *,
    remat: bool,
    train_vision: bool = True,
    train_action_token: bool = True,
) -> dict:
    """FLOPs of one training step from the forward costs.

    ``model_flops``: forward of every component + backward where the gradient flows: input
    gradients (1× the forward's linear FLOPs) everywhere on the gradient path, weight gradients
    (another 1×) on trainable components, 2× the attention products for their input gradients.
    ``hardware_flops`` adds what rematerialisation recomputes (:attr:`Cost.recompute` of the
    scanned VLM blocks on the gradient path). MFU uses ``model_flops``.
    """
    paths = stage_gradient_paths(
        kind, train_vision=train_vision, train_action_token=train_action_token
    )
    fwd = sum(c.flops for c in costs.values())
    bwd = 0.0
    recompute = 0.0
    for name, c in costs.items():
        if name not in paths["grad"]:
            continue
        bwd += c.linear * (2.0 if name in paths["trainable"] else 1.0) + 2.0 * c.attention
        if remat:
            recompute += c.recompute
    return {
        "forward_flops": fwd,
        "backward_flops": bwd,
        "model_flops": fwd + bwd,
        "hardware_flops": fwd + bwd + recompute,
        "trainable": sorted(paths["trainable"]),
        "gradient_path": sorted(paths["grad"]),
    }


def stage_model_flops(
    model_config, stage: Mapping[str, Any], *, batch: int, text_len: int
) -> float | None:
    """Model FLOPs of one optimiser step of a FALCON stage (``config.stages.<name>``) on a global
    batch of ``batch`` samples; None for stages the model does not cover (ESM pre-training)."""
    kind = stage["kind"]
    if kind not in ("stage1", "stage2", "vla_2d"):
        return None
    mc = model_config
    if kind == "vla_2d":  # the 2D VLA has no ESM
        mc = dataclasses.replace(mc, esm=None)
    costs = falcon_forward_cost(
        mc,
        batch=batch,
        window=mc.window,
        text_len=text_len,
        depth=mc.esm_depth,
        camera=mc.esm_camera,
        with_params=False,
    )
    return train_step_flops(
        costs,
        kind,
        remat=False,
        train_vision=stage.get("train_vision", True),
        train_action_token=stage.get("train_action_token", True),
    )["model_flops"]

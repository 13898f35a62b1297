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
from collections.abc import Mapping
from typing import Any

from falcon_jax.models import components
from falcon_jax.models.head import fusion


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


# Cost-model part -> the components (falcon_jax.models.components) whose weights its FLOPs multiply:
# a part takes weight gradients when one of them trains, input gradients when one of them is on the
# gradient path. The action token and the ESM heads have no FLOPs of their own here.
PART_COMPONENTS = {
    "clip_vision": ("vision",),
    "connector": ("connector",),
    "text_decoder": ("vlm",),
    "dino": ("esm",),
    "aggregator": ("esm",),
    "adapter": ("adapter", "fusion"),
    "predictor": ("predictor", "arm_head", "gripper_head"),
}


def param_groups(abstract_params: Any) -> dict[str, int]:
    """Parameter counts of the cost model's parts, from the real parameter tree (every leaf must
    belong to a component: ``components.UncoveredParameterError`` otherwise)."""
    by_part = components.count_by_part(abstract_params)
    get = lambda *names: sum(by_part.get(n, 0) for n in names)
    return {
        "clip_vision": get("vision"),
        "connector": get("connector"),
        "embedding_table": get("embedding_table"),
        "text_decoder": get("vlm", "action_token"),  # the decoder reads the [ACT] embedding
        "dino": get("dino"),
        "depth_embed": get("depth_embed"),
        "pose_embed": get("pose_embed"),
        "aggregator": get("esm"),
        "esm_heads": get("esm_heads"),  # never on the policy / stage 1–2 path
        "adapter": get("adapter", "fusion"),
        "predictor": get("predictor", "arm_head", "gripper_head"),
    }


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
      abstract_params: the parameter tree (``components.abstract_params(mc)``); computed when
        omitted.
      with_params: count parameters at all (False: FLOPs only, no parameter tree traced).
    """
    if with_params:
        tree = abstract_params if abstract_params is not None else components.abstract_params(mc)
        params = param_groups(tree)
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

        # the adapter and the fusion variant's own module (the registry's cost)
        lin, att = fusion.fusion_cost(head, steps=steps, tokens_per_frame=grid)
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


def stage_gradient_paths(stage: Mapping[str, Any] | str, *, spatial_into_vlm: bool = False) -> dict:
    """{'trainable': set, 'grad': set} of cost-model parts for a FALCON stage.

    Args:
      stage: ``config.stages.<name>`` (its ``trains``, else its kind's preset) or a stage kind.
      spatial_into_vlm: the adapter's output enters the VLM (``FalconConfig.spatial_into_vlm``).

    Derived from :func:`components.gradient_path` (the ESM is under stop-gradient): stage 2 trains
    the VLM and the adapter and the loss reaches them through the frozen predictor; stage 1 trains
    the adapter and the action token, whose gradient flows back through the whole (frozen) text
    decoder.
    """
    trains = set(components.stage_trains(stage))
    path = components.gradient_path(trains, spatial_into_vlm=spatial_into_vlm)
    return {
        "trainable": {p for p, cs in PART_COMPONENTS.items() if trains & set(cs)},
        "grad": {p for p, cs in PART_COMPONENTS.items() if path & set(cs)},
    }


def train_step_flops(
    costs: Mapping[str, Cost],
    stage: Mapping[str, Any] | str,
    *,
    remat: bool,
    spatial_into_vlm: bool = False,
) -> dict:
    """FLOPs of one training step from the forward costs.

    ``stage``: ``config.stages.<name>`` or a stage kind (:func:`stage_gradient_paths`).
    ``model_flops``: forward of every component + backward where the gradient flows: input
    gradients (1× the forward's linear FLOPs) everywhere on the gradient path, weight gradients
    (another 1×) on trainable components, 2× the attention products for their input gradients.
    ``hardware_flops`` adds what rematerialisation recomputes (:attr:`Cost.recompute` of the
    scanned VLM blocks on the gradient path). MFU uses ``model_flops``.
    """
    paths = stage_gradient_paths(stage, spatial_into_vlm=spatial_into_vlm)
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
        "trainable": sorted(paths["trainable"] & set(costs)),
        "gradient_path": sorted(paths["grad"] & set(costs)),
    }


def training_sample_cost(
    model_config, *, batch: int, text_len: int, with_params: bool = True
) -> dict[str, Cost]:
    """``falcon_forward_cost`` of ``batch`` training samples in the model's own layout: its window
    and the depth / camera inputs its ESM is trained with."""
    mc = model_config
    return falcon_forward_cost(
        mc,
        batch=batch,
        window=mc.window,
        text_len=text_len,
        depth=mc.esm_depth,
        camera=mc.esm_camera,
        with_params=with_params,
    )


def stage_model_flops(
    model_config, stage: Mapping[str, Any], *, batch: int, text_len: int
) -> float | None:
    """Model FLOPs of one optimiser step of a FALCON stage (``config.stages.<name>``) on a global
    batch of ``batch`` samples; None for stages the model does not cover (ESM pre-training)."""
    kind = stage["kind"]
    if kind == "esm_pretrain":
        return None
    mc = model_config
    if kind == "vla_2d":  # the 2D VLA has no ESM
        mc = dataclasses.replace(mc, esm=None)
    costs = training_sample_cost(mc, batch=batch, text_len=text_len, with_params=False)
    return train_step_flops(costs, stage, remat=False, spatial_into_vlm=mc.spatial_into_vlm)[
        "model_flops"
    ]

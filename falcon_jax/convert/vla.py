"""Official FALCON VLA checkpoints → a falcon_jax ``FalconConfig`` and parameter tree.

A VLA checkpoint (``.pt`` / ``.ckpt`` holding ``state_dict`` or ``model_state_dict``; DeepSpeed /
DDP prefixes removed by :func:`falcon_jax.convert.common.load_tensors`) has four parts:

=============================  ==============================================================
``model.backbone.*``           HF Kosmos-2 → ``vlm``            (:mod:`falcon_jax.convert.kosmos2`)
``model.action_token``         → ``action_token``
``model.act_head.vggt_net.*``  ESM → ``esm`` (or from a separate esm-1b file; the checkpoint
                               overrides it when it carries the tensors)  (:mod:`.esm`)
``model.act_head.*`` (rest)    adapter + predictor → ``head``   (:mod:`.heads`)
=============================  ==============================================================

Every key must land somewhere; the only tolerated extras are the two never-used ESM tensors and a
``model.lm_head.*`` alias of the head that the official eval wrapper creates (checked equal).
The official JSON config (shipped next to the checkpoint) becomes falcon_jax options: history /
chunk sizes, the head type, ``camera_gt_pt`` / ``depth_gt_pt`` → ESM conditioning fractions,
``use_hand_rgb`` → wrist view, and the benchmark's ESM pixel range (B1: CALVIN feeds 0–255).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

from falcon_jax.convert.common import ConversionError, StateDict, count_params
from falcon_jax.convert.esm import convert_esm_state_dict
from falcon_jax.convert.heads import convert_head, head_config_from_official
from falcon_jax.convert.kosmos2 import convert_hf_state_dict
from falcon_jax.models.esm import ESMConfig
from falcon_jax.models.falcon import FalconConfig
from falcon_jax.models.vlm import Kosmos2Config

BACKBONE = "model.backbone."
HEAD = "model.act_head."
ESM = "model.act_head.vggt_net."
TOKEN = "model.action_token"
LM_HEAD_ALIAS = "model.lm_head."
BENCHMARKS = ("calvin", "simpler", "real")
_HEAD_TYPES = {
    "FCDecoder_ESM": True,
    "LSTMDecoder_ESM": True,
    "FCDecoder": False,
    "LSTMDecoder": False,
}


def normalize_keys(tensors: Mapping[str, Any]) -> dict:
    """The official ``convert_old_state_dict``: keys get a ``model.`` prefix when they lack one."""
    out = {}
    for k, v in tensors.items():
        key = k if k.startswith("model.") else "model." + k
        if key in out:
            raise ConversionError(
                f"key {k!r} collides with another after adding the 'model.' prefix"
            )
        out[key] = v
    return out


def guess_benchmark(official_config: Mapping[str, Any] | None, path: str = "") -> str | None:
    """'calvin' / 'simpler' from the config's names and paths (the JSON has no explicit field)."""
    text = (repr(official_config or {}) + " " + path).lower()
    if "calvin" in text:
        return "calvin"
    if any(w in text for w in ("simpler", "bridge", "fractal", "google", "oxe", "rt_1", "rt-1")):
        return "simpler"
    return None


def falcon_config_from_official(
    official_config: Mapping[str, Any] | None,
    tensors: Mapping[str, Any],
    *,
    benchmark: str,
    vlm: Kosmos2Config | None = None,
    esm: ESMConfig | None = None,
) -> FalconConfig:
    """The falcon_jax model config of an official VLA checkpoint (JSON config + tensor shapes)."""
    if benchmark not in BENCHMARKS:
        raise ValueError(f"benchmark must be one of {BENCHMARKS}, got {benchmark!r}")
    cfg = dict(official_config or {})
    act = dict(cfg.get("act_head", {}))
    head_type = act.get("type")
    head_shapes = {
        k[len(HEAD) :]: tuple(np.shape(v))
        for k, v in tensors.items()
        if k.startswith(HEAD) and not k.startswith(ESM)
    }
    has_spatial = any(k.startswith("spatial_injector.") for k in head_shapes)
    if head_type is not None:
        if head_type not in _HEAD_TYPES:
            raise ValueError(
                f"act_head.type {head_type!r} is not supported (known: {sorted(_HEAD_TYPES)}; "
                "the point-cloud baseline FCDecoder_3D is not ported)"
            )
        if _HEAD_TYPES[head_type] != has_spatial:
            raise ConversionError(
                f"act_head.type {head_type!r} {'needs' if _HEAD_TYPES[head_type] else 'has no'} spatial_injector, "
                f"but the checkpoint {'lacks' if _HEAD_TYPES[head_type] else 'has'} 'model.act_head.spatial_injector.*'"
            )
    hp = {
        "in_features": act.get("in_features", 2048),
        "hidden_size": act.get("hidden_size", 1024),
        "fwd_pred_next_n": act.get("fwd_pred_next_n", cfg.get("fwd_pred_next_n", 1)),
        "window_size": act.get("window_size", cfg.get("window_size", 1)),
        "num_layers": act.get("num_layers", 4),
        "latent": act.get("latent", 1),
    }
    head = head_config_from_official(hp, head_shapes)
    if head.predictor == "mlp" and head.window != 1:
        head = dataclasses.replace(head, window=1)
    vlm = vlm or Kosmos2Config.full()
    esm = (esm or ESMConfig.full()) if has_spatial else None
    cam = float(act.get("camera_gt_pt", cfg.get("camera_gt_pt", 0.0)) or 0.0)
    dep = float(act.get("depth_gt_pt", cfg.get("depth_gt_pt", 0.0)) or 0.0)
    if head.predictor == "lstm":
        cam = dep = 0.0  # the official LSTM head never conditions its ESM (B4)
    return FalconConfig(
        vlm=vlm,
        esm=esm,
        head=head,
        use_wrist=bool(cfg.get("use_hand_rgb", False)),
        action_token_placement="before_eos",
        esm_pixel_range="byte" if benchmark == "calvin" else "unit",
        esm_depth=dep > 0,
        esm_depth_fraction=dep if dep > 0 else 1.0,
        esm_camera=cam > 0,
        esm_camera_fraction=cam if cam > 0 else 1.0,
    )


def convert_vla_state_dict(
    tensors: Mapping[str, Any],
    config: FalconConfig,
    *,
    esm_tensors: Mapping[str, Any] | None = None,
    source: str = "VLA checkpoint",
    shapes_only: bool = False,
) -> tuple[dict, list]:
    """Official VLA tensors (+ optional esm-1b tensors) → (params, reports), strict.

    ``shapes_only``: backbone and ESM tensors are shape-only (``jax.ShapeDtypeStruct``), so a
    full-size key list can be validated without allocating it (head tensors stay real; they are small).

    Raises:
      ConversionError: a missing, unmapped or mis-shaped key anywhere, named in the message.
    """
    tensors = normalize_keys(tensors)
    reports = []
    # The official eval wrapper aliases lm_head = act_head; such dumps repeat every head tensor.
    alias = {k: v for k, v in tensors.items() if k.startswith(LM_HEAD_ALIAS)}
    for k, v in alias.items():
        twin = HEAD + k[len(LM_HEAD_ALIAS) :]
        if twin not in tensors or not np.array_equal(np.asarray(v), np.asarray(tensors[twin])):
            raise ConversionError(
                f"{source}: {k!r} is not an alias of {twin!r} (the official lm_head = act_head)"
            )
    tensors = {k: v for k, v in tensors.items() if not k.startswith(LM_HEAD_ALIAS)}

    params: dict = {}
    vlm, rep = convert_hf_state_dict(tensors, config.vlm, prefix=BACKBONE, source=source)
    params["vlm"] = vlm
    reports.append(rep)
    if TOKEN not in tensors:
        raise ConversionError(f"{source}: missing key {TOKEN!r}")
    params["action_token"] = np.asarray(
        StateDict(tensors, source=source).take(TOKEN, (config.vlm.embed_dim,)), np.float32
    )
    if config.esm is not None:
        in_ckpt = any(k.startswith(ESM) for k in tensors)
        if in_ckpt:
            esm, rep = convert_esm_state_dict(
                tensors, config.esm, prefix=ESM, source=source, shapes_only=shapes_only
            )
        elif esm_tensors is not None:
            esm, rep = convert_esm_state_dict(
                esm_tensors, config.esm, source="ESM checkpoint", shapes_only=shapes_only
            )
        else:
            raise ConversionError(
                f"{source} has no 'model.act_head.vggt_net.*' tensors: pass the esm-1b file too"
            )
        params["esm"] = esm
        reports.append(rep)
    head_tensors = {
        k[len(HEAD) :]: v
        for k, v in tensors.items()
        if k.startswith(HEAD) and not k.startswith(ESM)
    }
    sd = StateDict(head_tensors, source=f"{source} (model.act_head)")
    params["head"] = convert_head(sd, config.head)
    reports.append(sd.finish(num_params=count_params(params["head"])))
    known = (BACKBONE, HEAD, TOKEN)
    stray = sorted(k for k in tensors if not k.startswith(known))
    if stray:
        raise ConversionError(f"{source}: unmapped keys: {', '.join(stray[:12])}")
    return params, reports


def official_statistics(
    stats_json: Mapping[str, Any],
    *,
    norm_action: bool = False,
    norm_min: float = -0.65,
    norm_max: float = 0.65,
) -> dict:
    """Official OXE dataset statistics (``action.{q01,q99,...}``) → falcon_jax statistics whose
    single un-normalisation equals the official two-step one (±0.65 ``unnoramalize_action`` when
    ``norm_action``, then q01/q99 BOUNDS_Q99): both are affine, so they compose into bounds
    ``[q01 + a·(q99 − q01), q01 + b·(q99 − q01)]`` with ``a = (norm_min + 1) / 2``, ``b = (norm_max + 1) / 2``.
    The gripper dim is left as the {0, 1} open vote (the policy thresholds it)."""
    act = stats_json["action"] if "action" in stats_json else stats_json
    q01 = np.asarray(act["q01"], np.float64)
    q99 = np.asarray(act["q99"], np.float64)
    if q01.shape != (7,) or q99.shape != (7,):
        raise ValueError(
            f"official statistics: expected 7-d q01/q99, got {q01.shape} / {q99.shape}"
        )
    a, b = ((norm_min + 1) / 2, (norm_max + 1) / 2) if norm_action else (0.0, 1.0)
    lo = q01 + a * (q99 - q01)
    hi = q01 + b * (q99 - q01)
    block = {
        k: [float(x) for x in np.asarray(act[k], np.float64)]
        for k in ("mean", "std", "q01", "q99", "min", "max")
        if k in act
    }
    block.update(
        normalization="bounds", min=lo.tolist(), max=hi.tolist(), mask=[True] * 6 + [False]
    )
    return {
        "action": block,
        "source": "official dataset_statistics",
        "num_transitions": stats_json.get("num_transitions"),
    }


def calvin_statistics(norm_min: float = -0.65, norm_max: float = 0.65) -> dict:
    """The official CALVIN ``norm_action`` bounds (clip to ±0.65, rescale) as falcon_jax statistics."""
    return {
        "action": {
            "normalization": "bounds",
            "min": [norm_min] * 7,
            "max": [norm_max] * 7,
            "mask": [True] * 6 + [False],
        },
        "source": "official CALVIN norm_action",
    }


def official_inputs(
    config: FalconConfig,
    statistics: Mapping[str, Any],
    *,
    text_length: int = 64,
) -> dict:
    """The ``inputs`` asset of a converted official checkpoint (``statistics``: dataset → the
    falcon_jax statistics of :func:`official_statistics` / :func:`calvin_statistics`).

    Official conventions: the Kosmos prompt ``"<grounding>An image of a robot {instruction}"``;
    the third view (+ the wrist view with ``use_hand_rgb``) at the VLM's image size; windows with
    no left padding (official CALVIN sampling, ``pad_history=False``); the ESM pixel range of the
    benchmark (B1). ``text_length`` is falcon_jax's token budget (the official tokenizer pads to
    the longest prompt; with the "before_eos" action token the budget does not change the
    prediction). The ESM input: the official SimplerEnv path black-pads the third view to a
    square before its resize (``"pad_square"``, falcon_official.md §1.2); the CALVIN path (the
    0–255 ``"byte"`` ESM range, B1) resizes its square 200×200 frames (``"stretch"``). A
    Kosmos-VLA-2D model has no ESM (``"stretch"``). The official SimplerEnv wrapper feeds the
    ESM RGB only, whatever the checkpoint's depth / camera conditioning; the CALVIN wrapper feeds
    depth when the model was trained with it, and never the camera (falcon_official.md §9).
    """
    from falcon_jax.data.inputs import ModelInputs

    square = config.esm is not None and config.esm_pixel_range != "byte"
    inputs = ModelInputs.for_model(
        config,
        statistics,
        text_length=text_length,
        pad_history=False,
        esm_preprocess="pad_square" if square else "stretch",
        use_depth=(config.esm is not None and config.esm_depth) and not square,
        use_camera=False,
    )
    inputs.check_model(config)
    return inputs.to_dict()

"""Does a trained FALCON use its spatial path? The same held-out frames through the trained policy
three times: as trained; *without* the path, the adapter's output layer zeroed (``t~ = 0``: for
the ``add`` fusion the fused feature is then exactly the action feature, the Kosmos-VLA-2D path
inside the same weights; the other fusions have trained parameters of their own that act on
``t~ = 0`` too — FiLM's and the gate's biases, cross-attention's value / output biases, the
VLM-token variant's inserted tokens — so for them *without* is not measured); and *shuffled*, the
ESM reading another held-out frame (its image, depth and cameras taken from the sample half the
measured set away: the samples are evenly strided over the held-out episodes, so another
episode's scene) while the VLM reads the right one.
*without* says whether the head depends on the spatial feature at all — but it also moves the
head's input off the distribution it was trained on; *shuffled* keeps that distribution and
removes only what the spatial feature says about this frame.

Per policy, over the compared action steps of each sample's newest-frame chunk (the chunk a served
policy acts on; ``action_mask``), in the model's normalised [-1, 1] action space:

- ``feature_ratio``: mean over samples of ||t~|| / ||t_act|| (newest frame) — how large the
  spatial feature is against the action feature it is added to (``None`` for a fusion without a
  pooled adapted feature);
- ``arm_spread``: RMS of (arm − its mean over the samples) — the scale the changes compare with;
- ``mse`` / ``gripper_accuracy``: arm MSE and open / close vote accuracy against the
  demonstrations, as trained;
- per counterfactual ``cf`` (``without``, ``shuffled``): ``arm_change_<cf>`` the RMS of (arm as
  trained − arm of ``cf``), ``mse_<cf>``, ``gripper_accuracy_<cf>``, and ``gripper_flips_<cf>`` the
  share of steps whose vote ``cf`` changes.

In an experiment (``python -m falcon_jax.experiments spatial NAME``) the frames are the held-out
collection the ESM-quality measurement reads (:mod:`falcon_jax.experiments.esm_quality`: the
training collection's tasks and variations, another name and seed), read through the data
pipeline as the policy's last stage read its training windows — with the depth / camera inputs
the arm's ``test_inputs`` names — and normalised with the checkpoint's own statistics. One
measurement per (trained policy, test inputs) is stored under ``evals/spatial-<key>.json``.
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from falcon_jax.experiments import esm_quality, store

log = logging.getLogger("falcon_jax.experiments")

# The adapter's last Dense (official ``spatial_injector.proj1.0``): zeroed, t~ = 0.
ADAPTER_OUTPUT = ("head", "spatial_injector", "proj1_0")
# How many held-out frames a policy is measured on, and the held-out collection's settings:
# the ESM-quality measurement's defaults, so the two share one collection.
SECTION = {k: esm_quality.DEFAULTS[k] for k in ("episodes", "seed", "batch_size", "batches")}
# The counterfactual policies: the spatial path removed (t~ = 0), and the spatial tokens of
# another held-out frame (the ESM's inputs of the sample half the measured set away).
COUNTERFACTUALS = ("without", "shuffled")
METRICS = (
    "feature_ratio",
    "arm_spread",
    "mse",
    "gripper_accuracy",
    *(
        f"{m}_{cf}"
        for cf in COUNTERFACTUALS
        for m in ("arm_change", "mse", "gripper_accuracy", "gripper_flips")
    ),
)


def without_spatial_path(params: Mapping) -> dict:
    """A copy of FALCON ``params`` whose adapter output layer (kernel and bias) is zero.

    Raises:
      ValueError: the tree has no adapter (a Kosmos-VLA-2D model), naming the missing key.
    """
    node: Any = params
    for i, key in enumerate(ADAPTER_OUTPUT):
        if not isinstance(node, Mapping) or key not in node:
            raise ValueError(
                f"without_spatial_path: no {'/'.join(ADAPTER_OUTPUT[: i + 1])} in the parameters "
                f"(a model without the spatial adapter has no spatial path to remove)"
            )
        node = node[key]
    out = dict(params)
    parent = out
    for key in ADAPTER_OUTPUT[:-1]:  # copy the path down to the layer; share everything else
        parent[key] = dict(parent[key])
        parent = parent[key]
    parent[ADAPTER_OUTPUT[-1]] = {k: np.zeros_like(v) for k, v in node.items()}
    return out


# The fusions for which t~ = 0 gives exactly the action feature whatever was trained: only the
# parameter-free add (FiLM, cross-attention and VLM tokens keep trained terms that act on zero).
EXACT_WITHOUT = ("add",)


@dataclasses.dataclass
class UseSums:
    """Running sums over the compared action steps (and samples) of one policy."""

    squared: float = 0.0
    gripper_correct: int = 0
    steps: int = 0
    ratio: float = 0.0
    ratio_samples: int = 0
    arms: list = dataclasses.field(default_factory=list)  # (steps, 6) per batch, for the spread
    # per counterfactual measured
    change: dict = dataclasses.field(default_factory=dict)
    squared_cf: dict = dataclasses.field(default_factory=dict)
    correct_cf: dict = dataclasses.field(default_factory=dict)
    flips: dict = dataclasses.field(default_factory=dict)

    def add(self, full: Mapping, others: Mapping[str, Mapping], target, mask) -> None:
        """One batch: ``full`` and the ``others`` (a subset of :data:`COUNTERFACTUALS`, the same
        in every batch) model outputs of the newest frame (``arm`` (N, C, 6), ``gripper``
        (N, C, 1); ``full`` also ``action_feature`` (N, D) and optionally
        ``spatial_feat_adapted`` (N, D)); ``target`` (N, C, 7) normalised demonstrations;
        ``mask`` (N, C)."""
        mask = np.asarray(mask, bool)
        m = mask[..., None]
        target = np.asarray(target, np.float64)
        demo = target[..., 6] > 0.5
        arm = np.asarray(full["arm"], np.float64)
        vote = np.asarray(full["gripper"]).reshape(mask.shape) > 0
        self.squared += float(np.where(m, (arm - target[..., :6]) ** 2, 0.0).sum())
        self.gripper_correct += int((vote == demo)[mask].sum())
        for name in others:
            arm_cf = np.asarray(others[name]["arm"], np.float64)
            vote_cf = np.asarray(others[name]["gripper"]).reshape(mask.shape) > 0
            change = float(np.where(m, (arm - arm_cf) ** 2, 0.0).sum())
            squared = float(np.where(m, (arm_cf - target[..., :6]) ** 2, 0.0).sum())
            self.change[name] = self.change.get(name, 0.0) + change
            self.squared_cf[name] = self.squared_cf.get(name, 0.0) + squared
            self.correct_cf[name] = self.correct_cf.get(name, 0) + int(
                (vote_cf == demo)[mask].sum()
            )
            self.flips[name] = self.flips.get(name, 0) + int((vote != vote_cf)[mask].sum())
        self.steps += int(mask.sum())
        self.arms.append(arm[mask])
        if full.get("spatial_feat_adapted") is not None:
            rows = mask.any(-1)
            adapted = np.linalg.norm(np.asarray(full["spatial_feat_adapted"], np.float64), axis=-1)
            feature = np.linalg.norm(np.asarray(full["action_feature"], np.float64), axis=-1)
            self.ratio += float((adapted / np.maximum(feature, 1e-12))[rows].sum())
            self.ratio_samples += int(rows.sum())

    def metrics(self) -> dict:
        if self.steps == 0:
            raise ValueError("spatial use: no action step was compared")
        values = 6 * self.steps
        arms = np.concatenate(self.arms)
        out = dict(
            feature_ratio=self.ratio / self.ratio_samples if self.ratio_samples else None,
            arm_spread=float(np.sqrt(np.mean((arms - arms.mean(0)) ** 2))),
            mse=self.squared / values,
            gripper_accuracy=self.gripper_correct / self.steps,
            action_steps=self.steps,
        )
        for name in COUNTERFACTUALS:  # None: not measured for this policy
            measured = name in self.change
            out[f"arm_change_{name}"] = (
                float(np.sqrt(self.change[name] / values)) if measured else None
            )
            out[f"mse_{name}"] = self.squared_cf[name] / values if measured else None
            out[f"gripper_accuracy_{name}"] = (
                self.correct_cf[name] / self.steps if measured else None
            )
            out[f"gripper_flips_{name}"] = self.flips[name] / self.steps if measured else None
        return out


def shuffle_spatial_inputs(batch: Mapping) -> dict:
    """``batch`` with the ESM's inputs (its image and, where present, depth and camera keys) of
    another sample: rolled by half the batch along the batch axis (pass the whole measured set
    as one batch: its samples are in collection order, so half of it away is another episode).
    The VLM's inputs are kept."""
    from falcon_jax.batch_keys import ESM_IMAGE_KEY

    b = len(batch["image_primary"])
    if b < 2:
        raise ValueError(f"shuffle_spatial_inputs: needs a batch of >= 2 samples, got {b}")
    out = dict(batch)
    source = batch.get(ESM_IMAGE_KEY, batch["image_primary"])
    out[ESM_IMAGE_KEY] = np.roll(source, b // 2, axis=0)
    for key in ESM_CONDITIONING_KEYS:
        if key in batch:
            out[key] = np.roll(batch[key], b // 2, axis=0)
    return out


# What the ESM reads besides its image (FALCON.spatial_tokens).
ESM_CONDITIONING_KEYS = (
    "depth_primary",
    "depth_mask_primary",
    "extrinsics_primary",
    "intrinsics_primary",
    "depth_frames",
    "camera_frames",
)


def measure_spatial_use(
    checkpoint: str, data: Any, *, statistics: Mapping[str, Mapping] | None = None
) -> dict:
    """Runs the policy of ``checkpoint`` as trained and as each of :data:`COUNTERFACTUALS` on the
    held-out split of ``data`` (a data config or its dict; ``batch_size`` / ``eval_num_batches``
    bound the samples).

    Args:
      statistics: per dataset of ``data``, the statistics to normalise with (default: the
        checkpoint's, which must then name every dataset).

    Returns:
      :data:`METRICS` (+ ``action_steps``).
    """
    import jax
    import jax.numpy as jnp

    from falcon_jax.data import DataConfig, make_eval_dataset
    from falcon_jax.models.falcon import FALCON, falcon_forward
    from falcon_jax.models.vlm.tokenizer import tokenizer_from_dict
    from falcon_jax.policy.holdout import load_checkpoint

    _, assets, mc, params = load_checkpoint(checkpoint)
    cfg = DataConfig.from_dict(data)
    if (cfg.window, cfg.chunk) != (mc.window, mc.head.chunk):
        raise ValueError(
            f"spatial use: data window / chunk ({cfg.window}, {cfg.chunk}) differ from the "
            f"model's ({mc.window}, {mc.head.chunk}) in {checkpoint!r}"
        )
    ablated_params = without_spatial_path(params)  # also: a model without the adapter is named
    iterator, _ = make_eval_dataset(
        cfg, tokenizer_from_dict(assets["tokenizer"]), statistics=statistics or assets["statistics"]
    )
    model = FALCON(mc)
    keep = ("arm", "gripper", "action_feature", "spatial_feat_adapted")

    @jax.jit
    def newest(p, batch):
        out = falcon_forward(model, p, batch)
        if "spatial_feat_adapted" in out and out["spatial_feat_adapted"].ndim != 3:
            del out["spatial_feat_adapted"]  # one adapted vector per token (no pooled feature)
        return {k: out[k][:, -1] for k in keep if k in out}

    def run(p, batch):
        return jax.device_get(newest(p, {k: jnp.asarray(v) for k, v in batch.items()}))

    batches = list(iterator)
    if not batches:
        raise ValueError(
            f"spatial use: the held-out split of {[e.name for e in cfg.datasets]} is empty"
        )
    # the shuffle pairs samples across the whole measured set, then runs in the same batches
    merged = {k: np.concatenate([b[k] for b in batches]) for k in batches[0]}
    rolled = shuffle_spatial_inputs(merged)
    sizes = np.cumsum([len(b["image_primary"]) for b in batches])[:-1]
    shuffled = [
        dict(zip(rolled, parts, strict=True))
        for parts in zip(*(np.split(rolled[k], sizes) for k in rolled), strict=True)
    ]
    exact = mc.head.fusion in EXACT_WITHOUT
    sums = UseSums()
    for batch, other in zip(batches, shuffled, strict=True):
        others = {"shuffled": run(params, other)}
        if exact:
            others["without"] = run(ablated_params, batch)
        mask = batch["action_mask"][:, -1] & batch["frame_mask"][:, -1:]
        sums.add(run(params, batch), others, batch["action"][:, -1], mask)
    return sums.metrics()


# ----------------------------------------------------------------------------- experiments


def uses_spatial_path(config: Any) -> bool:
    from falcon_jax.recipe.configs_lib import model_config_from

    mc = model_config_from(config)
    return mc.esm is not None and mc.head.use_spatial


def measure_stage(checkpoint: str, config: Any, stage: str, test_inputs: str) -> dict:
    """:func:`measure_spatial_use` of one experiment policy on the held-out collection of
    ``config.prepare`` (made when missing), read as ``stage`` read its training data, with the
    ESM inputs ``test_inputs`` names (:data:`falcon_jax.experiments.spec.TEST_INPUTS`: an input
    left out is not loaded, and the model runs without it)."""
    from falcon_jax.experiments.spec import TEST_INPUTS
    from falcon_jax.train.checkpoints import checkpoint_assets

    if not config.get("prepare"):
        raise ValueError(
            "spatial use: the experiment's data is not simulated (no 'prepare' section), so "
            "there is no held-out collection to measure on"
        )
    prepare, data = esm_quality.heldout_data(config, stage, SECTION)
    wanted = TEST_INPUTS[test_inputs]
    if wanted is not None:  # what the stage loads, less what the test leaves out
        data.update(
            load_depth=bool(data["load_depth"]) and wanted[0],
            load_camera=bool(data["load_camera"]) and wanted[1],
        )
    _, assets = checkpoint_assets(checkpoint)
    trained_on = list(assets["statistics"])
    if len(trained_on) != 1:
        raise ValueError(
            f"spatial use: {checkpoint!r} has statistics of {trained_on}; expected one dataset "
            "(the experiment's collection)"
        )
    stats = {prepare["name"]: assets["statistics"][trained_on[0]]}
    return measure_spatial_use(checkpoint, data, statistics=stats)


def measure_experiment(
    experiment: Any,
    seeds: Sequence[int],
    workdir: str,
    *,
    measure: Callable[[str, Any, str, str], dict] = measure_stage,
) -> dict:
    """Measures the last stage of every FALCON arm and seed of a finished ``experiment`` run, with
    the arm's test inputs (arms with the same trained stage and test inputs are measured once);
    writes ``<workdir>/<name>/spatial.{json,md}``.

    Raises:
      ValueError: an arm's last stage has not been trained (run the experiment first), naming it.
    """
    from falcon_jax.experiments.runner import plan_stages, seeded
    from falcon_jax.experiments.stats import seed_interval

    per_arm: dict[str, dict[int, dict]] = {}
    for arm in experiment.arms:
        if not uses_spatial_path(arm.config):
            continue
        per_arm[arm.name] = {}
        for seed in seeds:
            config = seeded(arm.config, seed, workdir)
            tok_key = store.digest(store.tokenizer_doc(config))
            plan = plan_stages(config, workdir, tok_key)[-1]
            if store.read_json(plan.marker) is None:
                raise ValueError(
                    f"spatial use: {experiment.name} arm {arm.name!r} seed {seed}: stage "
                    f"{plan.name} ({plan.key}) is not trained; run `python -m "
                    f"falcon_jax.experiments run {experiment.name}` first"
                )
            key = store.digest(
                dict(policy=plan.key, test_inputs=arm.test_inputs, spatial_use=SECTION)
            )
            path = os.path.join(workdir, "evals", f"spatial-{key}.json")
            stored = store.read_json(path)
            if stored is None or stored.get("key") != key:
                log.info("[experiments] %s seed %d: measuring the spatial path", arm.name, seed)
                result = measure(plan.checkpoints, plan.config, plan.name, arm.test_inputs)
                stored = dict(key=key, policy=plan.key, test_inputs=arm.test_inputs, result=result)
                store.write_json_atomic(stored, path)
            per_arm[arm.name][int(seed)] = stored["result"]
    if not per_arm:
        raise ValueError(f"spatial use: {experiment.name} has no arm with a spatial path")
    summary = {
        arm: {
            m: seed_interval([r[m] for r in runs.values()])
            for m in METRICS
            if all(r.get(m) is not None for r in runs.values())
        }
        for arm, runs in per_arm.items()
    }
    doc = dict(
        experiment=experiment.name,
        seeds=[int(s) for s in seeds],
        section=copy.deepcopy(SECTION),
        per_seed={a: {str(s): r for s, r in runs.items()} for a, runs in per_arm.items()},
        summary=summary,
    )
    out_dir = os.path.join(workdir, experiment.name)
    os.makedirs(out_dir, exist_ok=True)
    store.write_json_atomic(doc, os.path.join(out_dir, "spatial.json"))
    with open(os.path.join(out_dir, "spatial.md"), "w") as f:
        f.write(spatial_table(doc) + "\n")
    return doc


def _cell(interval: Mapping | None, scale: float = 1.0, digits: int = 3) -> str:
    if interval is None:
        return "–"
    mean = interval["mean"] * scale
    if interval["half_width"] is None:
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {interval['half_width'] * scale:.{digits}f}"


def spatial_table(doc: Mapping) -> str:
    """The ``spatial.md`` table: one row per FALCON arm, mean ± 95 % t-interval over seeds."""
    lines = [
        f"Spatial path of `{doc['experiment']}` (seeds {', '.join(map(str, doc['seeds']))}; "
        f"{doc['section']['batches']} batches of {doc['section']['batch_size']} held-out frames; "
        "arm values in the normalised action space; mean ± 95 % t-interval over seeds). "
        "*without*: the adapter's output zeroed (t~ = 0; measured for the add fusion only, '–' "
        "otherwise); *shuffled*: the ESM reads another held-out episode's frame.",
        "",
        "| arm | ‖t~‖ / ‖t_act‖ | arm MSE | without | shuffled | arm change without (RMS) "
        "| shuffled | arm spread (RMS) | gripper acc. (%) | without | shuffled |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for arm, s in doc["summary"].items():
        cells = [
            _cell(s.get("feature_ratio")),
            _cell(s.get("mse"), digits=4),
            _cell(s.get("mse_without"), digits=4),
            _cell(s.get("mse_shuffled"), digits=4),
            _cell(s.get("arm_change_without")),
            _cell(s.get("arm_change_shuffled")),
            _cell(s.get("arm_spread")),
            _cell(s.get("gripper_accuracy"), 100, 1),
            _cell(s.get("gripper_accuracy_without"), 100, 1),
            _cell(s.get("gripper_accuracy_shuffled"), 100, 1),
        ]
        lines.append(f"| {arm} | " + " | ".join(cells) + " |")
    return "\n".join(lines)

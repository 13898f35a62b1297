"""Offline evaluation on a held-out split: per action dimension, how close a checkpoint's action
chunks are to demonstrations it was not trained on.

:func:`evaluate_holdout` reads the held-out split of every dataset of a data config
(:func:`falcon_jax.data.make_eval_dataset`: the dataset's eval split when converted, else the
last ``val_fraction`` of its training episodes), normalised with the checkpoint's own statistics,
and runs the training forward on it (:func:`falcon_jax.models.falcon.falcon_forward`, which the
served policy replays bit-exactly). Each sample contributes the chunk of its newest history frame
— the chunk a served policy acts on — over the chunk steps inside the episode (``action_mask``):

- arm dimensions x, y, z, roll, pitch, yaw: the mean squared error in the dataset's own units
  (prediction and target un-normalised with the checkpoint's statistics; a target beyond the
  normalisation bounds counts at the bound, as training saw it) and in the model's normalised
  [−1, 1] space (comparable across dimensions and datasets);
- gripper: the accuracy of the open / close vote (sigmoid > 0.5) against the demonstrated state.

Writes ``holdout.json`` (everything), ``holdout.md`` (one table per dataset) and
``holdout.png`` (normalised MSE per arm dimension and gripper accuracy, a bar per dataset).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from falcon_jax.policy.metrics import save_figure, write_json

ARM_DIMS = ("x", "y", "z", "roll", "pitch", "yaw")
GRIPPER = "gripper"
FILES = ("holdout.json", "holdout.md", "holdout.png")


@dataclasses.dataclass
class ErrorSums:
    """Running sums over compared action steps of one dataset.

    Attributes:
      squared: (6,) summed squared arm error in the dataset's units.
      squared_normalized: (6,) the same in the normalised space.
      gripper_correct: action steps whose gripper vote matches the demonstration.
      steps: action steps compared; samples: samples they came from.
    """

    squared: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(6))
    squared_normalized: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(6))
    gripper_correct: int = 0
    steps: int = 0
    samples: int = 0

    def add(
        self,
        arm: np.ndarray,
        gripper_logits: np.ndarray,
        target: np.ndarray,
        mask: np.ndarray,
        stats: Mapping[str, Any],
    ) -> None:
        """Adds N samples' chunks.

        Args:
          arm: (N, C, 6) predicted normalised arm actions.
          gripper_logits: (N, C) or (N, C, 1) gripper logits (open when > 0).
          target: (N, C, 7) demonstrated normalised actions (gripper 1 = open).
          mask: (N, C) bool, the chunk steps to compare.
          stats: the dataset's statistics (``{"action": {...}}``) the actions were normalised with.
        """
        from falcon_jax.data.stats import unnormalize_actions

        arm = np.asarray(arm, np.float64)
        target = np.asarray(target, np.float64)
        mask = np.asarray(mask, bool)
        logits = np.asarray(gripper_logits, np.float64).reshape(mask.shape)
        if arm.shape != (*mask.shape, 6) or target.shape != (*mask.shape, 7):
            raise ValueError(
                f"ErrorSums.add: expected arm (N, C, 6) and target (N, C, 7) for mask "
                f"{mask.shape}, got arm {arm.shape}, target {target.shape}"
            )
        zeros = np.zeros_like(arm[..., :1])
        units = np.asarray(unnormalize_actions(np.concatenate([arm, zeros], -1), stats))[..., :6]
        want = np.asarray(unnormalize_actions(target, stats))[..., :6]
        m = mask[..., None]
        self.squared += np.where(m, (units - want) ** 2, 0.0).sum((0, 1))
        self.squared_normalized += np.where(m, (arm - target[..., :6]) ** 2, 0.0).sum((0, 1))
        self.gripper_correct += int(((logits > 0) == (target[..., 6] > 0.5))[mask].sum())
        self.steps += int(mask.sum())
        self.samples += int(mask.any(-1).sum())

    def metrics(self) -> dict[str, dict[str, float]]:
        """``{"x": {"mse", "mse_normalized"}, …, "yaw": …, "gripper": {"accuracy"}}``."""
        if self.steps == 0:
            raise ValueError("ErrorSums.metrics: no action step was compared")
        out = {
            d: {
                "mse": float(self.squared[i] / self.steps),
                "mse_normalized": float(self.squared_normalized[i] / self.steps),
            }
            for i, d in enumerate(ARM_DIMS)
        }
        out[GRIPPER] = {"accuracy": self.gripper_correct / self.steps}
        return out


def load_checkpoint(checkpoint: str, step: int | None = None):
    """(step, assets, model config, params) of a checkpoint, in the model's plain layout."""
    import jax
    import jax.numpy as jnp

    from falcon_jax.models.falcon import FalconConfig
    from falcon_jax.recipe.summary import abstract_params
    from falcon_jax.train.checkpoints import ParamSource, checkpoint_assets, load_params

    step, assets = checkpoint_assets(checkpoint, step)
    for key in ("model_config", "tokenizer", "statistics"):
        if key not in assets:
            raise ValueError(f"checkpoint {checkpoint!r} step {step} has no {key!r} asset")
    mc = FalconConfig.from_dict(assets["model_config"])
    target = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), abstract_params(mc))
    params, _ = load_params(target, [ParamSource({"": ""}, checkpoint=checkpoint, step=step)])
    return step, assets, mc, params


def _held_out_label(data, name: str, split: str) -> str:
    entry = next((e for e in data.datasets if e.name == name), None)
    train_split = entry.train_split if entry and entry.train_split else data.train_split
    if split == train_split:
        return f"the last {100 * data.val_fraction:g} % of split {split!r}"
    return f"split {split!r}"


def evaluate_holdout(
    checkpoint: str,
    data: Any,
    out_dir: str,
    *,
    batch_size: int = 16,
    max_samples: int = 0,
    step: int | None = None,
) -> dict:
    """Evaluates ``checkpoint`` on the held-out split of ``data`` and writes :data:`FILES`.

    Args:
      checkpoint: a stage's ``checkpoints/`` dir (or a converted checkpoint) with the
        ``model_config``, ``tokenizer`` and ``statistics`` assets.
      data: the data config the checkpoint was trained with (a ``DataConfig`` or its dict, e.g.
        ``falcon_jax.recipe.stages.stage_data_config``); its window / chunk / views must be the
        model's.
      batch_size: samples per forward call (the last call is padded; every sample counts once).
      max_samples: evaluate this many samples, evenly strided over the split (0 = all).

    Returns:
      The ``holdout.json`` document: ``checkpoint``, ``step`` and per dataset ``held_out``,
      ``episodes``, ``samples``, ``action_steps`` and ``dimensions`` (:meth:`ErrorSums.metrics`).
    """
    import jax
    import jax.numpy as jnp

    from falcon_jax.data import DataConfig, make_eval_dataset
    from falcon_jax.models.falcon import FALCON, falcon_forward
    from falcon_jax.models.vlm.tokenizer import tokenizer_from_dict

    if batch_size < 1 or max_samples < 0:
        raise ValueError(
            f"evaluate_holdout: expected batch_size >= 1 and max_samples >= 0, got "
            f"{batch_size}, {max_samples}"
        )
    step, assets, mc, params = load_checkpoint(checkpoint, step)
    statistics = assets["statistics"]
    # one sample per pipeline batch; the forward batches them itself (no sample dropped)
    cfg = dataclasses.replace(
        DataConfig.from_dict(data), batch_size=1, eval_num_batches=max_samples
    )
    names = [e.name for e in cfg.datasets]
    missing = [n for n in names if n not in statistics]
    if missing:
        raise ValueError(
            f"checkpoint {checkpoint!r} step {step}: no statistics for datasets {missing} "
            f"(it has {sorted(statistics)}); evaluate on the datasets it was trained on"
        )
    if (cfg.window, cfg.chunk) != (mc.window, mc.head.chunk):
        raise ValueError(
            f"evaluate_holdout: data window / chunk ({cfg.window}, {cfg.chunk}) differ from the "
            f"model's ({mc.window}, {mc.head.chunk})"
        )
    iterator, info = make_eval_dataset(
        cfg, tokenizer_from_dict(assets["tokenizer"]), statistics=statistics
    )
    model = FALCON(mc)
    forward = jax.jit(lambda p, b: falcon_forward(model, p, b))
    sums = {name: ErrorSums() for name in info.names}

    def run(samples: list[dict]) -> None:
        n = len(samples)
        padded = samples + [samples[0]] * (batch_size - n)  # one compiled shape
        batch = {k: np.concatenate([s[k] for s in padded]) for k in padded[0]}
        out = forward(params, {k: jnp.asarray(v) for k, v in batch.items()})
        arm = np.asarray(out["arm"][:n, -1])  # (n, C, 6): the newest frame's chunk
        grip = np.asarray(out["gripper"][:n, -1])
        target = batch["action"][:n, -1]
        mask = batch["action_mask"][:n, -1] & batch["frame_mask"][:n, -1:]
        ids = batch["dataset_id"][:n]
        for d, name in enumerate(info.names):
            rows = ids == d
            if rows.any():
                sums[name].add(arm[rows], grip[rows], target[rows], mask[rows], statistics[name])

    pending: list[dict] = []
    for sample in iterator:
        pending.append(sample)
        if len(pending) == batch_size:
            run(pending)
            pending = []
    if pending:
        run(pending)

    result: dict = {"checkpoint": os.path.abspath(checkpoint), "step": step, "datasets": {}}
    for report in info.report:
        name = report["dataset"]
        result["datasets"][name] = {
            "held_out": _held_out_label(cfg, name, report["split"]),
            "episodes": report["episodes"],
            "samples": sums[name].samples,
            "action_steps": sums[name].steps,
            "chunk": mc.head.chunk,
            "dimensions": sums[name].metrics(),
        }
    if jax.process_index() == 0:  # every process evaluates the whole split; one writes
        os.makedirs(out_dir, exist_ok=True)
        write_json(result, os.path.join(out_dir, FILES[0]))
        with open(os.path.join(out_dir, FILES[1]), "w") as f:
            f.write(holdout_table(result))
        plot_holdout(result, os.path.join(out_dir, FILES[2]))
    return result


def holdout_table(result: Mapping) -> str:
    """The ``holdout.md`` text: one Markdown table per dataset (rows = action dimensions)."""
    lines = []
    for name, r in result["datasets"].items():
        lines += [
            f"### Held-out evaluation: {name} (checkpoint step {result['step']})",
            "",
            f"{r['episodes']} episodes ({r['held_out']}), {r['samples']} samples, "
            f"{r['action_steps']} action steps (chunks of {r['chunk']}).",
            "",
            "| dimension | MSE | MSE (normalised) | accuracy |",
            "|---|---|---|---|",
        ]
        dims = r["dimensions"]
        for d in ARM_DIMS:
            lines.append(f"| {d} | {dims[d]['mse']:.4g} | {dims[d]['mse_normalized']:.4g} | |")
        lines += [f"| {GRIPPER} | | | {100 * dims[GRIPPER]['accuracy']:.1f} % |", ""]
    return "\n".join(lines)


def plot_holdout(result: Mapping, path: str) -> str:
    """``holdout.png``: normalised MSE per arm dimension (left) and gripper accuracy (right), a
    bar per dataset. Returns ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(result["datasets"])
    width = 0.8 / max(len(names), 1)
    fig, (ax, gx) = plt.subplots(1, 2, figsize=(8.5, 3.6), gridspec_kw={"width_ratios": [3, 1.2]})
    x = np.arange(len(ARM_DIMS))
    for j, name in enumerate(names):
        dims = result["datasets"][name]["dimensions"]
        offset = (j - (len(names) - 1) / 2) * width
        ax.bar(x + offset, [dims[d]["mse_normalized"] for d in ARM_DIMS], width, label=name)
        gx.bar(j, 100 * dims[GRIPPER]["accuracy"], 0.6, label=name)
    ax.set_xticks(x)
    ax.set_xticklabels(ARM_DIMS)
    ax.set_ylabel("MSE (normalised actions)")
    ax.set_title("arm")
    gx.set_xticks(range(len(names)))
    gx.set_xticklabels(names, rotation=20, ha="right")
    gx.set_ylim(0, 105)
    gx.set_ylabel("accuracy (%)")
    gx.set_title(GRIPPER)
    if len(names) > 1:
        ax.legend(fontsize=8)
    fig.suptitle(f"held-out evaluation, checkpoint step {result['step']}")
    fig.tight_layout()
    return save_figure(fig, path)


def holdout_from_config(config: Any, workdir: str) -> dict:
    """``train.py``'s step after the last stage of a config with a ``holdout`` section: evaluates
    ``<workdir>/<last stage>/checkpoints`` on the held-out split of ``config.data`` into
    ``<workdir>/holdout/``, prints the table and the command that serves the checkpoint."""
    from falcon_jax.models.falcon import FalconConfig
    from falcon_jax.recipe.configs_lib import to_jsonable
    from falcon_jax.recipe.stages import stage_data_config
    from falcon_jax.train.checkpoints import checkpoint_assets

    name = list(config.run_stages)[-1]
    checkpoint = os.path.join(workdir, name, "checkpoints")
    _, assets = checkpoint_assets(checkpoint)
    model = FalconConfig.from_dict(assets["model_config"])
    data = stage_data_config(config, name, model)
    options = to_jsonable(config.holdout)
    out_dir = os.path.join(workdir, "holdout")
    result = evaluate_holdout(
        checkpoint,
        data,
        out_dir,
        batch_size=int(options.get("batch_size", 16)),
        max_samples=int(options.get("max_samples", 0)),
    )
    print(holdout_table(result))
    print(
        f"held-out results: {os.path.join(out_dir, FILES[1])} (json: {FILES[0]}, plot: {FILES[2]})"
    )
    print(f"serve the policy: python -m falcon_jax.serve --checkpoint {checkpoint}")
    return result

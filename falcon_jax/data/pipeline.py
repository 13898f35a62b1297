"""The grain training and evaluation pipelines over the converted store.

``make_dataset(config, tokenizer, *, seed, process_index, process_count) -> (iterator, info)``

Per process (multi-host: each process reads a disjoint shard of every dataset)::

    dataset i:  range(num_samples_i)[process_index::process_count]
                  .shuffle(seed_i).repeat()           global shuffle, reshuffled every epoch
    mixture:    MapDataset.mix(datasets, proportions)  deterministic proportional interleave
                  .random_map(load_sample)              window + chunk + decode + resize + augment
                  .batch(batch_size)                    (per-index RNG: bit-exact, any #workers)
    iterator:   .to_iter_dataset(ReadOptions(threads)) [.mp_prefetch(num_workers)]

Everything is a pure function of (seed, element index), so the iterator state is just the
position: ``get_state()`` is a small JSON-serialisable dict and ``set_state`` resumes on exactly
the next batch. TensorFlow is never imported here.

The batch is the "Training batch" of docs/design.md (see :data:`BATCH_KEYS` and docs/data.md).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from falcon_jax.data import images as img_lib
from falcon_jax.data.config import ESM_IMAGE_KEY, VIEW_KEYS, DataConfig, falcon_prompt
from falcon_jax.data.errors import DataValidationError, where
from falcon_jax.data.inputs import view_pixels
from falcon_jax.data.mixes import resolve_mix
from falcon_jax.data.registry import OXE_DATASETS
from falcon_jax.data.stats import (
    compute_statistics,
    fixed_bounds_statistics,
    normalize_actions,
)
from falcon_jax.data.store import EpisodeStore, available_splits, decode_field, store_path
from falcon_jax.data.windows import SampleIndex, active_anchors, window_rows


@dataclasses.dataclass
class DataInfo:
    """What ``make_dataset`` returns beside the iterator.

    Attributes:
      statistics: dataset name → statistics dict (JSON-serialisable; its ``action`` block is
        exactly what was used to normalise, so ``unnormalize_actions(a, statistics[name])``
        inverts the pipeline). Save it into every checkpoint.
      report: one dict per dataset (episodes, frames, samples, cameras, action dims, weight...).
      names: dataset names in ``dataset_id`` order.
      weights: the normalised sampling probabilities actually used (after balancing).
      element_spec: batch key → (shape, dtype name).
      config: the DataConfig as a dict.
    """

    statistics: dict[str, dict]
    report: list[dict]
    names: list[str]
    weights: list[float]
    element_spec: dict[str, tuple[tuple[int, ...], str]]
    config: dict

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self))


# --------------------------------------------------------------------------- sources
@dataclasses.dataclass
class _Source:
    """Everything a worker needs to materialise samples of one dataset (picklable)."""

    name: str
    dataset_id: int
    store: EpisodeStore
    episodes: np.ndarray  # (E, 2) start, length — all episodes of the store
    index: SampleIndex  # over the selected episodes
    action_stats: dict
    proprio_stats: dict | None
    normalization: str
    text_row: np.ndarray  # (E,) row into the token table (−1 = unused episode)
    views: tuple[str, ...]  # requested views that exist in this store
    zero_views: tuple[str, ...]  # requested views this store lacks (missing_view="zeros")


def _entries(cfg: DataConfig) -> list[tuple[str, float, Any]]:
    entries: list[tuple[str, float, Any]] = []
    if cfg.mix:
        entries += [(n, w, None) for n, w in resolve_mix(cfg.mix)]
    explicit = {e.name: e for e in cfg.datasets}
    names = [n for n, _, _ in entries]
    for e in cfg.datasets:
        if e.name in names:
            i = names.index(e.name)
            entries[i] = (e.name, e.weight, e)
        else:
            entries.append((e.name, e.weight, e))
    if not entries:
        raise DataValidationError("config.data: neither 'mix' nor 'datasets' names a dataset")
    resolve_mix([(n, w) for n, w, _ in entries])  # duplicate / weight checks
    return [(n, w, explicit.get(n)) for n, w, _ in entries]


def _open_store(cfg: DataConfig, name: str, split: str) -> EpisodeStore | None:
    if not cfg.data_dir:
        raise DataValidationError("config.data.data_dir is empty: set it to the converted store")
    if not os.path.isdir(cfg.data_dir):
        raise DataValidationError(f"config.data.data_dir {cfg.data_dir!r} does not exist")
    if not os.path.isdir(os.path.join(cfg.data_dir, name)):
        have = sorted(
            d for d in os.listdir(cfg.data_dir) if os.path.isdir(os.path.join(cfg.data_dir, d))
        )
        if name in OXE_DATASETS:
            raise DataValidationError(
                f"{where(name)}: registered but not converted under data_dir {cfg.data_dir!r} "
                f"(has {have}); run `python -m falcon_jax.data.ingest rlds --name {name} ...`"
            )
        raise DataValidationError(
            f"{where(name)}: unknown dataset — not converted under data_dir {cfg.data_dir!r} "
            f"(has {have}) and not in the registry (known: {sorted(OXE_DATASETS)})"
        )
    if split not in available_splits(cfg.data_dir, name):
        return None
    return EpisodeStore(store_path(cfg.data_dir, name, split), dataset=name)


def _episode_selection(cfg: DataConfig, name: str, train_split: str, eval_split: str):
    """(train store, train episode ids, eval store, eval episode ids)."""
    train = _open_store(cfg, name, train_split)
    if train is None:
        raise DataValidationError(
            f"{where(name, split=train_split)}: split not converted; available: "
            f"{available_splits(cfg.data_dir, name)}"
        )
    ev = _open_store(cfg, name, eval_split) if eval_split != train_split else None
    e_train = train.num_episodes
    if ev is not None:
        return train, np.arange(e_train), ev, np.arange(ev.num_episodes)
    n_hold = int(np.floor(e_train * cfg.val_fraction)) if cfg.val_fraction > 0 else 0
    if n_hold == 0 and cfg.val_fraction > 0 and e_train > 1:
        n_hold = 1
    keep = e_train - n_hold
    return train, np.arange(keep), train, np.arange(keep, e_train)


def _check_store(
    cfg: DataConfig, store: EpisodeStore, episodes: np.ndarray, name: str, split: str
) -> tuple[tuple[str, ...], tuple[str, ...]]:
    meta = store.meta
    views = tuple(v for v in cfg.views if v in meta["views"])
    missing = tuple(v for v in cfg.views if v not in meta["views"])
    if missing and cfg.missing_view == "error":
        raise DataValidationError(
            f"{where(name, split=split, key=VIEW_KEYS[missing[0]])}: config.data.views asks for "
            f"{list(cfg.views)} but the dataset has cameras {meta['views']} (set "
            f"config.data.missing_view='zeros' to pad with black frames)"
        )
    if cfg.load_depth and "primary" not in meta["depth_views"]:
        raise DataValidationError(
            f"{where(name, split=split, key='depth_primary')}: config.data.load_depth is on but "
            f"the dataset has no primary depth (depth views: {meta['depth_views']})"
        )
    if cfg.load_camera:
        for k in ("intrinsics_primary", "extrinsics_primary"):
            if k not in meta["camera_arrays"]:
                raise DataValidationError(
                    f"{where(name, split=split, key=k)}: config.data.load_camera is on but the "
                    f"store has no {k} (has {meta['camera_arrays']})"
                )
    if meta["action_dim"] != 7 or store.actions.shape[1:] != (7,):
        raise DataValidationError(
            f"{where(name, split=split, key='action')}: expected (N, 7) actions, got "
            f"{store.actions.shape}"
        )
    if store.actions.dtype != np.float32:
        raise DataValidationError(
            f"{where(name, split=split, key='action')}: expected float32, got {store.actions.dtype}"
        )
    lengths = store.episodes[:, 1]
    empty = np.flatnonzero(lengths[episodes] <= 0)
    if empty.size:
        raise DataValidationError(
            f"{where(name, int(episodes[empty[0]]), split=split)}: empty episode (0 steps)"
        )
    acts = store.actions
    finite = np.isfinite(acts).all(axis=1)
    if finite.all():
        return views, missing
    for e in episodes:  # locate the offending episode for the message
        s, n = store.episodes[e]
        block = acts[s : s + n]
        if not finite[s : s + n].all():
            t, d = np.argwhere(~np.isfinite(block))[0]
            raise DataValidationError(
                f"{where(name, int(e), 'action', split=split)}: non-finite value "
                f"{block[t, d]} at step {int(t)}, dim {int(d)}"
            )
    return views, missing


class _Tokens:
    """Tokenises every distinct prompt once at construction (errors name the episode)."""

    def __init__(self, tokenizer, cfg: DataConfig):
        self.tokenizer, self.cfg = tokenizer, cfg
        self.rows: dict[str, int] = {}
        self.ids: list[np.ndarray] = []
        self.mask: list[np.ndarray] = []
        # "Tokenises to nothing" = no token other than the tokenizer's special ids (when it
        # exposes bos/eos/pad/unk ids, as falcon_jax.models.vlm.tokenizer does), else no more
        # tokens than the empty string gets. A tokenizer may reject "" itself (the Kosmos one
        # does): its own error is then reported for the offending instruction.
        self.special_ids = {
            int(getattr(tokenizer, a))
            for a in ("bos_id", "eos_id", "pad_id", "unk_id")
            if isinstance(getattr(tokenizer, a, None), (int, np.integer))
        }
        self.empty_count: int | None = None
        if not self.special_ids:
            try:
                self.empty_count = int(self._call([""])[1].sum())
            except DataValidationError:
                raise
            except Exception:  # noqa: BLE001 — the tokenizer rejects empty text
                self.empty_count = None

    def _tokenises_to_nothing(self, ids: np.ndarray, mask: np.ndarray) -> bool:
        if self.special_ids:
            return not any(int(i) not in self.special_ids for i in ids[mask])
        return self.empty_count is not None and int(mask.sum()) <= self.empty_count

    def _call(self, texts: list[str]):
        ids, mask = self.tokenizer.batch(texts, self.cfg.text_length)
        ids, mask = np.asarray(ids), np.asarray(mask)
        if ids.shape != (len(texts), self.cfg.text_length) or mask.shape != ids.shape:
            raise DataValidationError(
                f"tokenizer.batch returned ids {ids.shape} / mask {mask.shape}, expected "
                f"({len(texts)}, {self.cfg.text_length})"
            )
        return ids.astype(np.int32), mask.astype(bool)

    def add(self, instructions: Sequence[str], episode_ids: Sequence[int], name: str) -> np.ndarray:
        """Row of every episode's prompt in the table; raises for bad instructions."""
        first_episode: dict[str, int] = {}
        for instr, e in zip(instructions, episode_ids):
            first_episode.setdefault(instr, int(e))
        new = [
            t for t in first_episode if falcon_prompt(t, self.cfg.prompt_template) not in self.rows
        ]
        for i in range(0, len(new), 512):
            part = new[i : i + 512]
            try:
                bare_ids, bare_mask = self._call(part)
            except DataValidationError:
                raise
            except Exception as err:  # noqa: BLE001 — the tokenizer's own error (e.g. too long)
                bad = self._find_failing(part, bare=True)
                raise DataValidationError(
                    f"{where(name, first_episode[bad], 'language')}: tokenizer failed on "
                    f"{bad!r}: {err}"
                ) from err
            for t, a, m in zip(part, bare_ids, bare_mask):
                if self._tokenises_to_nothing(a, m):
                    what = (
                        "only special tokens"
                        if self.special_ids
                        else "no tokens beyond those of the empty string"
                    )
                    raise DataValidationError(
                        f"{where(name, first_episode[t], 'language')}: instruction {t!r} "
                        f"tokenises to nothing ({what})"
                    )
            prompts = [falcon_prompt(t, self.cfg.prompt_template) for t in part]
            try:
                ids, mask = self._call(prompts)
            except DataValidationError:
                raise
            except Exception as err:
                bad = self._find_failing(part, bare=False)
                raise DataValidationError(
                    f"{where(name, first_episode[bad], 'language')}: prompt "
                    f"{falcon_prompt(bad, self.cfg.prompt_template)!r} does not fit "
                    f"config.data.text_length={self.cfg.text_length}: {err}"
                ) from err
            for p, a, b in zip(prompts, ids, mask):
                self.rows[p] = len(self.ids)
                self.ids.append(a)
                self.mask.append(b)
        return np.asarray(
            [self.rows[falcon_prompt(t, self.cfg.prompt_template)] for t in instructions], np.int32
        )

    def _find_failing(self, texts: list[str], bare: bool) -> str:
        for t in texts:
            try:
                self._call([t if bare else falcon_prompt(t, self.cfg.prompt_template)])
            except Exception:  # noqa: BLE001 — locating the offending text
                return t
        return texts[0]

    def table(self) -> tuple[np.ndarray, np.ndarray]:
        L = self.cfg.text_length
        if not self.ids:
            return np.zeros((0, L), np.int32), np.zeros((0, L), bool)
        return np.stack(self.ids), np.stack(self.mask)


def _statistics(
    cfg: DataConfig, store: EpisodeStore, episodes: np.ndarray, name: str, normalization: str
) -> dict:
    rows = np.unique(np.concatenate([np.arange(s, s + n) for s, n in store.episodes[episodes]]))
    stats = compute_statistics(
        store,
        rows,
        num_trajectories=len(episodes),
        spec_fingerprint=json.dumps(store.meta.get("spec", {}), sort_keys=True),
        cache_dir=cfg.stats_cache_dir or None,
        exact_limit=cfg.stats_exact_limit,
        bins=cfg.stats_bins,
    )
    stats = json.loads(json.dumps(stats))
    if normalization == "fixed":
        stats["action_data"] = stats["action"]
        stats["action"] = fixed_bounds_statistics(*cfg.fixed_bounds, name=name)["action"]
        stats["action"]["normalization"] = "bounds_q99"
        stats["proprio"]["normalization"] = "bounds_q99"
    else:
        stats["action"]["normalization"] = normalization
        stats["proprio"]["normalization"] = normalization
    return stats


def _build_sources(
    cfg: DataConfig, tokenizer, *, role: str, statistics: Mapping[str, dict] | None = None
):
    tokens = _Tokens(tokenizer, cfg)
    sources, report, weights, full_stats = [], [], [], {}
    for d_id, (name, weight, entry) in enumerate(_entries(cfg)):
        train_split = entry.train_split if entry and entry.train_split else cfg.train_split
        eval_split = entry.eval_split if entry and entry.eval_split else cfg.eval_split
        normalization = entry.normalization if entry and entry.normalization else cfg.normalization
        train, train_eps, ev, eval_eps = _episode_selection(cfg, name, train_split, eval_split)
        store, episodes = (train, train_eps) if role == "train" else (ev, eval_eps)
        split = train_split if role == "train" or store is train else eval_split
        if episodes.size == 0:
            raise DataValidationError(
                f"{where(name, split=split)}: no episodes for {role} (held-out fraction "
                f"{cfg.val_fraction} of {train.num_episodes} episodes)"
            )
        views, zero_views = _check_store(cfg, store, episodes, name, split)
        lang = [store.language[e] for e in episodes]
        unlabeled = [int(e) for e, t in zip(episodes, lang) if not t.strip()]
        if unlabeled and not cfg.skip_unlabeled:
            raise DataValidationError(
                f"{where(name, unlabeled[0], 'language', split=split)}: empty instruction "
                f"({len(unlabeled)} such episodes; set config.data.skip_unlabeled=True to drop "
                f"them)"
            )
        if unlabeled:
            keep = np.asarray([t.strip() != "" for t in lang])
            episodes = episodes[keep]
            lang = [t for t, k in zip(lang, keep) if k]
            if episodes.size == 0:
                raise DataValidationError(f"{where(name, split=split)}: every episode is unlabeled")
        text_row = np.full(store.num_episodes, -1, np.int32)
        text_row[episodes] = tokens.add(lang, episodes, name)
        if statistics is not None and name in statistics:
            stats = statistics[name]
        else:
            stats = _statistics(cfg, train, train_eps, name, normalization)
        full_stats[name] = stats
        keep, idle_skipped = None, 0
        if name in cfg.skip_idle:
            keep = active_anchors(
                store.actions,
                store.episodes[episodes],
                first_anchor=0 if cfg.pad_history else cfg.window - 1,
                chunk=cfg.chunk,
            )
            idle_skipped = int((~keep).sum())
        index = SampleIndex(
            store.episodes[episodes, 1],
            episodes,
            history=cfg.window,
            pad_history=cfg.pad_history,
            keep=keep,
        )
        if len(index) == 0 and idle_skipped:
            raise DataValidationError(
                f"{where(name, split=split)}: every anchor has an all-zero action chunk "
                f"(config.data.skip_idle lists this dataset)"
            )
        if len(index) == 0:
            raise DataValidationError(
                f"{where(name, split=split)}: no sample fits window={cfg.window} with "
                f"pad_history=False (every episode is shorter than the window)"
            )
        sources.append(
            _Source(
                name=name,
                dataset_id=d_id,
                store=store,
                episodes=np.asarray(store.episodes),
                index=index,
                action_stats=stats["action"],
                proprio_stats=stats.get("proprio") if cfg.normalize_proprio else None,
                normalization=stats["action"]["normalization"],
                text_row=text_row,
                views=views,
                zero_views=zero_views,
            )
        )
        weights.append(weight * (len(index) if cfg.balance_weights else 1.0))
        meta = store.meta
        report.append(
            {
                "dataset": name,
                "dataset_id": d_id,
                "split": split,
                "episodes": int(episodes.size),
                "frames": int(store.episodes[episodes, 1].sum()),
                "samples": len(index),
                "skipped_unlabeled": len(unlabeled),
                "skipped_idle_anchors": idle_skipped,
                "cameras": meta["views"],
                "image_shapes": meta["image_shapes"],
                "image_formats": meta["image_formats"],
                "depth": meta["depth_views"],
                "action_dim": meta["action_dim"],
                "proprio_dim": meta["proprio_dim"],
                "weight": float(weight),
                "normalization": stats["action"]["normalization"],
            }
        )
    w = np.asarray(weights, np.float64)
    probs = (w / w.sum()).tolist()
    for r, p in zip(report, probs):
        r["sampling_probability"] = p
    return sources, report, probs, tokens.table(), full_stats


# --------------------------------------------------------------------------- sample loading
class LoadSample:
    """(dataset_id, sample index) → one sample dict (numpy). Picklable for grain workers."""

    def __init__(
        self,
        sources: list[_Source],
        cfg: DataConfig,
        token_ids: np.ndarray,
        token_mask: np.ndarray,
        proprio_dim: int,
        augment: bool,
    ):
        self.sources, self.cfg = sources, cfg
        self.token_ids, self.token_mask = token_ids, token_mask
        self.proprio_dim = proprio_dim
        self.augment = augment and cfg.augment.enabled

    def __call__(self, element, rng: np.random.Generator | None = None) -> dict[str, np.ndarray]:
        d, k = int(element[0]), int(element[1])
        src = self.sources[d]
        cfg = self.cfg
        e, t = src.index.locate(k)
        start, length = (int(x) for x in src.episodes[e])
        rows, act_rows, frame_mask, action_mask = window_rows(
            start, length, t, cfg.window, cfg.chunk
        )
        out: dict[str, np.ndarray] = {}
        actions = np.asarray(src.store.actions[act_rows.reshape(-1)], np.float32)
        actions = normalize_actions(actions, src.action_stats)
        if cfg.binarize_gripper:
            actions[:, -1] = (actions[:, -1] > 0.5).astype(np.float32)
        out["action"] = actions.reshape(cfg.window, cfg.chunk, 7)
        out["action_mask"] = action_mask
        out["frame_mask"] = frame_mask
        if cfg.load_proprio:
            prop = np.asarray(src.store.proprio[rows], np.float32)
            if src.proprio_stats is not None:
                prop = normalize_actions(prop, src.proprio_stats, mask=[True] * prop.shape[1])
            pad = self.proprio_dim - prop.shape[1]
            out["proprio"] = np.pad(prop, ((0, 0), (0, pad))) if pad > 0 else prop
        row = src.text_row[e]
        out["text_ids"] = self.token_ids[row]
        out["text_mask"] = self.token_mask[row]
        out["dataset_id"] = np.int32(src.dataset_id)

        unique_rows, inverse = np.unique(rows, return_inverse=True)
        want = list(unique_rows)
        goal_row = start + length - 1
        if cfg.goal_image:
            want.append(goal_row)
        records = src.store.read_frames(want)
        aug = cfg.augment
        jitter = img_lib.sample_jitter(rng, aug) if self.augment and aug.jitter else None
        size = cfg.image_size
        pad_square = cfg.esm_preprocess == "pad_square"
        primary_box = None
        primary_shift = (0, np.zeros((cfg.window, 2), np.int64))  # (pad, (T, 2) offsets)
        for view in src.views:
            hw = tuple(src.store.meta["image_shapes"][view][:2])
            box = None
            if self.augment and aug.crop and (view != "wrist" or aug.wrist_crop):
                box = img_lib.sample_crop(rng, hw[0], hw[1], aug)
            esm_view = pad_square and view == "primary"
            frames, esm_frames = [], []
            for rec in records[: len(unique_rows)]:
                fmt, payload, shape = rec[f"image/{view}"]
                im = img_lib.to_pil(fmt, payload, shape)
                frames.append(view_pixels(im, size, box, jitter))  # as the policy decodes
                if esm_view:
                    esm_frames.append(img_lib.esm_square_frame(im, size[0], box, jitter))
            stack = np.stack(frames)[inverse]
            pad = aug.pad_for(view) if self.augment else 0
            if pad > 0:  # RandomShiftsAug at the model resolution, after the resize
                shifts = img_lib.sample_frame_shifts(rng, pad, cfg.window, aug.shift_draw)
                stack = img_lib.shift_frames(stack, pad, shifts)
                if view == "primary":
                    primary_shift = (pad, shifts)
            out[VIEW_KEYS[view]] = stack
            if esm_view:
                # the ESM's own view of the same frames (crop, jitter and shift as the VLM's)
                out[ESM_IMAGE_KEY] = img_lib.shift_frames(
                    np.stack(esm_frames)[inverse], *primary_shift
                )
            if view == "primary":
                primary_box = box
            if view == "primary" and cfg.goal_image:
                fmt, payload, shape = records[-1]["image/primary"]
                out["goal_image_primary"] = img_lib.resize_frame(
                    img_lib.to_pil(fmt, payload, shape), size, box, jitter=jitter
                )
        for view in src.zero_views:
            out[VIEW_KEYS[view]] = np.zeros((cfg.window, *size, 3), np.uint8)
            if pad_square and view == "primary":
                out[ESM_IMAGE_KEY] = out[VIEW_KEYS[view]]
        if cfg.load_depth:
            box = primary_box
            depth, mask = [], []
            for rec in records[: len(unique_rows)]:
                d_arr = decode_field(*rec["depth/primary"])
                depth.append(img_lib.resize_depth(d_arr, size, box))
                if "depth_mask/primary" in rec:
                    m = decode_field(*rec["depth_mask/primary"])
                else:
                    m = np.isfinite(d_arr) & (d_arr > 0)
                mask.append(img_lib.resize_depth(m, size, box))
            depth_arr = np.stack(depth)[inverse].astype(np.float32)[..., None]
            mask_arr = np.stack(mask)[inverse].astype(bool)[..., None]
            out["depth_primary"] = img_lib.shift_frames(depth_arr, *primary_shift)[..., 0]
            out["depth_mask_primary"] = img_lib.shift_frames(mask_arr, *primary_shift)[..., 0]
        if cfg.load_camera:
            hw = tuple(src.store.meta["image_shapes"]["primary"][:2])
            box = primary_box
            k_raw = np.asarray(src.store.array("intrinsics_primary")[rows], np.float32)
            k_new = img_lib.adjust_intrinsics(k_raw, hw, size, box)
            pad, shifts = primary_shift  # (T, 2) per-frame (dy, dx)
            k_new[..., 0, 2] -= shifts[:, 1] - pad  # output pixel u shows input u + dx − pad
            k_new[..., 1, 2] -= shifts[:, 0] - pad
            out["intrinsics_primary"] = k_new
            out["extrinsics_primary"] = np.asarray(
                src.store.array("extrinsics_primary")[rows], np.float32
            )
        return out


# --------------------------------------------------------------------------- entry points
def _element_spec(cfg: DataConfig, proprio_dim: int, views: Sequence[str]) -> dict:
    B, T, C, L = cfg.batch_size, cfg.window, cfg.chunk, cfg.text_length
    H, W = cfg.image_size
    spec = {VIEW_KEYS[v]: ((B, T, H, W, 3), "uint8") for v in views}
    if cfg.esm_preprocess == "pad_square":
        spec[ESM_IMAGE_KEY] = ((B, T, H, W, 3), "uint8")
    if cfg.load_depth:
        spec["depth_primary"] = ((B, T, H, W), "float32")
        spec["depth_mask_primary"] = ((B, T, H, W), "bool")
    if cfg.load_camera:
        spec["intrinsics_primary"] = ((B, T, 3, 3), "float32")
        spec["extrinsics_primary"] = ((B, T, 3, 4), "float32")
    if cfg.load_proprio:
        spec["proprio"] = ((B, T, proprio_dim), "float32")
    if cfg.goal_image:
        spec["goal_image_primary"] = ((B, H, W, 3), "uint8")
    spec.update(
        {
            "action": ((B, T, C, 7), "float32"),
            "action_mask": ((B, T, C), "bool"),
            "frame_mask": ((B, T), "bool"),
            "text_ids": ((B, L), "int32"),
            "text_mask": ((B, L), "bool"),
            "dataset_id": ((B,), "int32"),
        }
    )
    return spec


def _print_report(report: list[dict], role: str) -> None:
    head = (
        f"{'dataset':<52} {'split':<6} {'episodes':>8} {'frames':>9} {'samples':>9} "
        f"{'p':>6}  cameras / depth / action / proprio"
    )
    print(f"[falcon_jax.data] {role} mixture")
    print(head)
    for r in report:
        print(
            f"{r['dataset']:<52} {r['split']:<6} {r['episodes']:>8} {r['frames']:>9} "
            f"{r['samples']:>9} {r['sampling_probability']:>6.3f}  {r['cameras']} / "
            f"{r['depth']} / {r['action_dim']} / {r['proprio_dim']}"
            + (f"  (skipped {r['skipped_unlabeled']} unlabeled)" if r["skipped_unlabeled"] else "")
            + (
                f"  (skipped {r['skipped_idle_anchors']} idle anchors)"
                if r["skipped_idle_anchors"]
                else ""
            )
        )


def _grain_seed(seed: int, *salt: int) -> int:
    h = hashlib.sha256(json.dumps([int(seed), *salt]).encode()).digest()
    return int.from_bytes(h[:4], "little")


def _to_iter(ds, cfg: DataConfig):
    import grain

    threads = max(cfg.read_threads, 1)
    it_ds = ds.to_iter_dataset(
        grain.ReadOptions(
            num_threads=threads, prefetch_buffer_size=max(cfg.prefetch_batches, threads)
        )
    )
    if cfg.num_workers > 0:
        it_ds = it_ds.mp_prefetch(
            grain.MultiprocessingOptions(
                num_workers=cfg.num_workers, per_worker_buffer_size=cfg.worker_buffer_size
            )
        )
    return it_ds


def make_dataset(
    config: Any, tokenizer, *, seed: int, process_index: int = 0, process_count: int = 1
):
    """The infinite, shuffled, mixed training iterator of one process.

    Args:
      config: a ``DataConfig``, a dict / ConfigDict of its fields, or a full config with a
        ``data`` field.
      tokenizer: an object with ``batch(texts, max_length) -> (ids (N, L) int32, mask (N, L)
        bool)`` that raises on over-long text.
      seed: the data seed (same seed → same batches).
      process_index / process_count: this process's shard (multi-host).

    Returns:
      ``(iterator, info)``: a grain ``DatasetIterator`` of batch dicts (docs/design.md
      "Training batch"; ``get_state()`` / ``set_state()`` JSON-serialisable) and a
      :class:`DataInfo`.
    """
    import grain

    cfg = _as_config(config)
    if not 0 <= process_index < process_count:
        raise DataValidationError(
            f"process_index {process_index} outside [0, process_count={process_count})"
        )
    sources, report, probs, (tok_ids, tok_mask), stats = _build_sources(
        cfg, tokenizer, role="train"
    )
    proprio_dim = cfg.proprio_dim or max(s.store.meta["proprio_dim"] for s in sources)
    for s in sources:
        if s.store.meta["proprio_dim"] > proprio_dim:
            raise DataValidationError(
                f"{where(s.name, key='proprio')}: {s.store.meta['proprio_dim']} dims exceed "
                f"config.data.proprio_dim={proprio_dim}"
            )
    parts = []
    for s in sources:
        n = len(s.index)
        if n < process_count:
            raise DataValidationError(
                f"{where(s.name)}: {n} samples cannot be sharded over {process_count} processes"
            )
        ds = grain.MapDataset.range(n)[process_index::process_count]
        ds = ds.shuffle(seed=_grain_seed(seed, s.dataset_id)).repeat()
        ds = ds.map(_Tag(s.dataset_id))
        parts.append(ds)
    mixed = grain.MapDataset.mix(parts, probs) if len(parts) > 1 else parts[0]
    loader = LoadSample(sources, cfg, tok_ids, tok_mask, proprio_dim, augment=True)
    mixed = mixed.random_map(loader, seed=_grain_seed(seed, 10_000_019))
    mixed = mixed.batch(cfg.batch_size, drop_remainder=True)
    iterator = iter(_to_iter(mixed, cfg))
    if cfg.verbose and process_index == 0:
        _print_report(report, "training")
    views = tuple(cfg.views)
    info = DataInfo(
        statistics=stats,
        report=report,
        names=[s.name for s in sources],
        weights=probs,
        element_spec=_element_spec(cfg, proprio_dim, views),
        config=cfg.to_dict(),
    )
    return iterator, info


def make_eval_dataset(
    config: Any,
    tokenizer,
    *,
    statistics: Mapping[str, dict] | None = None,
    process_index: int = 0,
    process_count: int = 1,
):
    """A finite, deterministic iterator over the held-out split of every dataset.

    Samples are taken in order (dataset by dataset, evenly strided when
    ``config.data.eval_num_batches`` limits them), without augmentation, sharded per process,
    last partial batch dropped. Pass the training ``info.statistics`` so evaluation uses the
    training normalisation (default: computed from the training split, same cache).
    """
    import grain

    cfg = _as_config(config)
    sources, report, probs, (tok_ids, tok_mask), stats = _build_sources(
        cfg, tokenizer, role="eval", statistics=statistics
    )
    proprio_dim = cfg.proprio_dim or max(s.store.meta["proprio_dim"] for s in sources)
    elements = np.concatenate(
        [
            np.stack([np.full(len(s.index), s.dataset_id), np.arange(len(s.index))], 1)
            for s in sources
        ]
    ).astype(np.int64)
    if cfg.eval_num_batches:
        want = cfg.eval_num_batches * cfg.batch_size * process_count
        if want < len(elements):
            pick = np.linspace(0, len(elements) - 1, want).round().astype(np.int64)
            elements = elements[pick]
    elements = elements[process_index::process_count]
    if len(elements) < cfg.batch_size:
        raise DataValidationError(
            f"eval split has {len(elements)} samples for this process, fewer than "
            f"config.data.batch_size={cfg.batch_size}"
        )
    loader = LoadSample(sources, cfg, tok_ids, tok_mask, proprio_dim, augment=False)
    ds = grain.MapDataset.source([tuple(e) for e in elements.tolist()]).map(loader)
    ds = ds.batch(cfg.batch_size, drop_remainder=True)
    iterator = iter(_to_iter(ds, cfg))
    if cfg.verbose and process_index == 0:
        _print_report(report, "evaluation")
    info = DataInfo(
        statistics=stats,
        report=report,
        names=[s.name for s in sources],
        weights=probs,
        element_spec=_element_spec(cfg, proprio_dim, cfg.views),
        config=cfg.to_dict(),
    )
    return iterator, info


class _Tag:
    def __init__(self, dataset_id: int):
        self.dataset_id = dataset_id

    def __call__(self, k):
        return (self.dataset_id, int(k))


def _as_config(config: Any) -> DataConfig:
    if isinstance(config, DataConfig):
        return config
    if hasattr(config, "data") and not isinstance(config, Mapping):
        return DataConfig.from_dict(config.data)
    if isinstance(config, Mapping) and "data" in config and isinstance(config["data"], Mapping):
        return DataConfig.from_dict(config["data"])
    return DataConfig.from_dict(config)

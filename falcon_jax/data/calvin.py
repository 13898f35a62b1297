"""CALVIN reader: ``episode_XXXXXXX.npz`` frames + ``lang_annotations/auto_lang_ann.npy``.

Layout of one CALVIN task directory (``task_ABC_D``, ``task_ABCD_D``, ``task_D_D``, ``debug``)::

    <task_dir>/training/episode_0000000.npz ...     one file per frame
    <task_dir>/training/lang_annotations/auto_lang_ann.npy
    <task_dir>/validation/...                       (environment D for ABC→D and ABCD→D)

Each language annotation ``(start, end)`` (end inclusive, 64-frame segments in the release)
becomes one episode of the store, with ``rel_actions`` (7-D relative EEF action, position ×50 /
orientation ×20 pre-scaled and clipped to [−1, 1] by CALVIN, gripper −1 close / +1 open →
{0, 1}), ``robot_obs`` (15) as proprio, ``rgb_static`` (200×200) as the primary view,
``rgb_gripper`` (84×84) as the wrist view and ``depth_static`` as primary depth (non-finite →
0, masked). Segments overlap; frames are written once (see :mod:`falcon_jax.data.store`).
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import numpy as np

from falcon_jax.data.errors import DataValidationError, where
from falcon_jax.data.transforms import StandardEpisode

CALVIN_SPLITS = {"train": "training", "val": "validation"}
_FRAME_KEYS = ("rel_actions", "robot_obs", "rgb_static", "rgb_gripper")


def calvin_split_dir(task_dir: str, split: str) -> str:
    if split not in CALVIN_SPLITS:
        raise DataValidationError(
            f"CALVIN split {split!r} unknown; expected one of {sorted(CALVIN_SPLITS)}"
        )
    path = os.path.join(os.fspath(task_dir), CALVIN_SPLITS[split])
    if not os.path.isdir(path):
        raise DataValidationError(
            f"dataset 'calvin' split {split!r}: directory {path!r} does not exist"
        )
    return path


def load_annotations(split_dir: str, *, dataset: str = "calvin") -> list[tuple[int, int, str]]:
    """``[(start, end_inclusive, instruction)]`` from ``auto_lang_ann.npy``."""
    path = os.path.join(split_dir, "lang_annotations", "auto_lang_ann.npy")
    if not os.path.exists(path):
        raise DataValidationError(
            f"{where(dataset, key='lang_annotations/auto_lang_ann.npy')}: missing file {path!r}"
        )
    ann = np.load(path, allow_pickle=True).item()
    try:
        spans = ann["info"]["indx"]
        texts = ann["language"]["ann"]
    except (KeyError, TypeError):
        raise DataValidationError(
            f"{where(dataset, key='auto_lang_ann.npy')}: expected a dict with "
            f"['info']['indx'] and ['language']['ann'] in {path!r}"
        ) from None
    if len(spans) != len(texts):
        raise DataValidationError(
            f"{where(dataset, key='auto_lang_ann.npy')}: {len(spans)} spans but {len(texts)} "
            f"instructions in {path!r}"
        )
    return [(int(s), int(e), str(t)) for (s, e), t in zip(spans, texts)]


def _load_frame(split_dir: str, idx: int, dataset: str, episode: int) -> dict[str, np.ndarray]:
    path = os.path.join(split_dir, f"episode_{idx:07d}.npz")
    if not os.path.exists(path):
        raise DataValidationError(f"{where(dataset, episode)}: missing frame file {path!r}")
    with np.load(path) as f:
        missing = [k for k in _FRAME_KEYS if k not in f.files]
        if missing:
            raise DataValidationError(
                f"{where(dataset, episode, missing[0])}: {path!r} lacks keys {missing}; "
                f"has {sorted(f.files)}"
            )
        return {k: f[k] for k in f.files if k in _FRAME_KEYS + ("depth_static",)}


def merged_ranges(segments: list[tuple[int, int, str]]) -> list[tuple[int, int]]:
    """Union of the annotated frame ranges, as sorted disjoint inclusive ``(start, end)``."""
    out: list[list[int]] = []
    for s, e, _ in sorted(segments):
        if out and s <= out[-1][1] + 1:
            out[-1][1] = max(out[-1][1], e)
        else:
            out.append([s, e])
    return [(s, e) for s, e in out]


def iter_calvin_chunks(
    split_dir: str,
    *,
    dataset: str = "calvin",
    with_depth: bool = True,
    max_segments: int | None = None,
) -> Iterator[tuple[int, StandardEpisode, list[tuple[int, int, str]]]]:
    """Yields ``(first_frame_index, frames_as_episode, segments_inside)`` per merged range."""
    segments = load_annotations(split_dir, dataset=dataset)
    if max_segments is not None:
        segments = segments[:max_segments]
    if not segments:
        raise DataValidationError(f"{where(dataset)}: no language annotations in {split_dir!r}")
    for k, (s, e, text) in enumerate(segments):
        if e < s:
            raise DataValidationError(
                f"{where(dataset, k)}: annotation span ({s}, {e}) ends before it starts"
            )
        if not text.strip():
            raise DataValidationError(f"{where(dataset, k, 'language')}: empty instruction")
    for s, e in merged_ranges(segments):
        frames = [_load_frame(split_dir, i, dataset, i) for i in range(s, e + 1)]
        actions = np.stack([f["rel_actions"] for f in frames]).astype(np.float32)
        bad = ~np.isfinite(actions)
        if bad.any():
            t, d = np.argwhere(bad)[0]
            raise DataValidationError(
                f"{where(dataset, s + int(t), 'rel_actions')}: non-finite value at dim {int(d)}"
            )
        actions[:, 6] = (actions[:, 6] + 1.0) / 2.0  # −1 close / +1 open → {0, 1}
        ep = StandardEpisode(
            images={
                "primary": np.stack([f["rgb_static"] for f in frames]).astype(np.uint8),
                "wrist": np.stack([f["rgb_gripper"] for f in frames]).astype(np.uint8),
            },
            image_formats={"primary": "raw", "wrist": "raw"},
            action=actions,
            proprio=np.stack([f["robot_obs"] for f in frames]).astype(np.float32),
            language="",
        )
        if with_depth and all("depth_static" in f for f in frames):
            depth = np.stack([f["depth_static"] for f in frames]).astype(np.float32)
            valid = np.isfinite(depth) & (depth > 0)
            ep.depth["primary"] = np.where(valid, depth, 0.0).astype(np.float32)
            ep.depth_mask["primary"] = valid
        inside = [seg for seg in segments if s <= seg[0] and seg[1] <= e]
        yield s, ep, inside

"""LeRobot (v2.1 / v3.0) datasets on local disk → the random-access episode store.

A LeRobot dataset is ``meta/`` (``info.json``, episode and task tables), ``data/`` (Parquet rows,
one per frame) and ``videos/`` (MP4 per camera). v2.1 keeps one Parquet and one MP4 per episode
(``meta/episodes.jsonl``, ``meta/tasks.jsonl``); v3.0 concatenates many episodes per file and
locates each through ``meta/episodes/chunk-*/file-*.parquet`` (``data/chunk_index``,
``data/file_index``, ``dataset_from_index``, ``videos/<key>/from_timestamp`` …) and
``meta/tasks.parquet``. docs/data.md lists the layout facts this reader relies on.

Features become FALCON's standard episode through a :class:`~falcon_jax.data.registry.DatasetSpec`
— the same mapping vocabulary as a declared RLDS dataset — whose field expressions name LeRobot
features (flat column names such as ``observation.state``), e.g.::

    {"images": {"primary": "observation.images.top", "wrist": "observation.images.wrist"},
     "arm": ["action[:6]"], "gripper": "action[6]", "gripper_rule": "clip01",
     "proprio": ["observation.state"], "language": "task",
     "relabel_arm_from_state": "action[:6]"}   # absolute actions → forward differences

Conversion streams one episode at a time (memory: one episode's encoded frames plus, for v3.0,
the mapped columns of one data file), checks everything it reads (a missing file, a video with
fewer frames than the Parquet rows, a feature absent or of the wrong shape, a timestamp gap, each
a :class:`DataValidationError` naming the file and episode) and resumes after a kill: every
finished episode is kept in ``<out>/<name>/.<split>.lerobot-resume/`` until the stores are
published, and a rerun with the same inputs and settings decodes only the episodes not yet there.
The splits' stores are published together once all are written (as the RLDS converter's).
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import hashlib
import json
import os
import shutil
import sys
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from falcon_jax.data.errors import DataCorruptionError, DataValidationError, where
from falcon_jax.data.ingest import progress_bar, publish_together
from falcon_jax.data.registry import DatasetSpec, Field
from falcon_jax.data.store import StoreWriter, encode_image, pack_record, unpack_record
from falcon_jax.data.transforms import StandardEpisode, standardize_episode

SUPPORTED_VERSIONS = ("v2.1", "v3.0")
# LeRobot's default timestamp tolerance (LeRobotDataset(tolerance_s=1e-4)): consecutive rows are
# 1/fps apart within it, and a video frame matches a row when their times agree within it.
DEFAULT_TOLERANCE_S = 1e-4
TASK_FIELD = "task"  # the instruction: the task string of each row's task_index
IMAGE_DTYPES = ("video", "image")
NUMERIC_DTYPES = (
    "float16",
    "float32",
    "float64",
    "int8",
    "int16",
    "int32",
    "int64",
    "uint8",
    "bool",
)
RESUME_SUFFIX = ".lerobot-resume"
_INFO_KEYS = ("codebase_version", "fps", "features", "data_path")


# --------------------------------------------------------------------------- layout
@dataclasses.dataclass(frozen=True)
class LeRobotLayout:
    """``meta/info.json`` of one dataset (the keys this reader uses)."""

    root: str
    name: str
    version: str  # "v2.1" | "v3.0"
    fps: float
    features: dict[str, dict]
    data_path: str  # template relative to root
    video_path: str | None
    chunks_size: int
    total_episodes: int
    splits: dict[str, str]  # split → "first:end" episode range
    info_sha: str  # of info.json's bytes (resume fingerprint)

    def path(self, rel: str) -> str:
        return os.path.join(self.root, rel)

    def frame_shape(self, key: str) -> tuple[int, int, int]:
        """(H, W, 3) of an image/video feature (``shape`` ordered by its ``names``)."""
        ft = self.features[key]
        shape, names = list(ft.get("shape") or []), list(ft.get("names") or [])
        if len(shape) != 3:
            raise DataValidationError(
                f"{where(self.name, key=key, file=self.path('meta/info.json'))}: image feature "
                f"shape {shape}, expected 3 dims (height, width, channels)"
            )
        if names and names[0] in ("channel", "channels"):
            shape = [shape[1], shape[2], shape[0]]
        return tuple(int(s) for s in shape)


def _read_json(path: str, dataset: str) -> Any:
    if not os.path.exists(path):
        raise DataCorruptionError(f"{where(dataset, file=path)}: missing")
    try:
        with open(path, "rb") as f:
            return json.loads(f.read())
    except ValueError as e:
        raise DataValidationError(f"{where(dataset, file=path)}: not valid JSON: {e}") from e


def _read_jsonl(path: str, dataset: str) -> list[dict]:
    if not os.path.exists(path):
        raise DataCorruptionError(f"{where(dataset, file=path)}: missing")
    rows = []
    with open(path) as f:
        for line_no, line in enumerate(f, 1):
            if line.strip():
                try:
                    rows.append(json.loads(line))
                except ValueError as e:
                    raise DataValidationError(
                        f"{where(dataset, file=path)}: line {line_no} is not valid JSON: {e}"
                    ) from e
    return rows


def _read_parquet(path: str, dataset: str, episode: Any = None, columns=None):
    """The named columns of a Parquet file (all when ``None``); a missing one, or a file that is
    missing or unreadable, raises naming the file."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    loc = where(dataset, episode, file=path)
    if not os.path.exists(path):
        raise DataCorruptionError(f"{loc}: Parquet file missing")
    try:
        names = pq.read_schema(path).names
        absent = [c for c in columns or () if c not in names]
        if absent:
            raise DataValidationError(f"{loc}: columns {absent} absent (it has {names})")
        return pq.read_table(path, columns=columns)
    except (OSError, pa.ArrowException) as e:
        raise DataCorruptionError(f"{loc}: unreadable Parquet file: {e}") from e


def open_layout(root: str | os.PathLike, name: str) -> LeRobotLayout:
    """Reads and checks ``meta/info.json``."""
    root = os.fspath(root)
    info_path = os.path.join(root, "meta", "info.json")
    if not os.path.isdir(root):
        raise DataValidationError(f"{where(name, file=root)}: LeRobot dataset root does not exist")
    info = _read_json(info_path, name)
    missing = [k for k in _INFO_KEYS if k not in info]
    if missing:
        raise DataValidationError(f"{where(name, file=info_path)}: lacks the keys {missing}")
    version = str(info["codebase_version"])
    if version not in SUPPORTED_VERSIONS:
        raise DataValidationError(
            f"{where(name, file=info_path)}: codebase_version {version!r}; this reader supports "
            f"{SUPPORTED_VERSIONS} (upgrade older datasets with LeRobot's converters)"
        )
    splits = info.get("splits") or {}
    if not splits:
        raise DataValidationError(f"{where(name, file=info_path)}: 'splits' is empty or missing")
    with open(info_path, "rb") as f:
        sha = hashlib.sha256(f.read()).hexdigest()
    return LeRobotLayout(
        root=root,
        name=name,
        version=version,
        fps=float(info["fps"]),
        features=dict(info["features"]),
        data_path=str(info["data_path"]),
        video_path=info.get("video_path"),
        chunks_size=int(info.get("chunks_size", 1000)),
        total_episodes=int(info.get("total_episodes", -1)),
        splits={str(k): str(v) for k, v in splits.items()},
        info_sha=sha,
    )


# --------------------------------------------------------------------------- episodes + tasks
@dataclasses.dataclass(frozen=True)
class EpisodeRef:
    """Where one episode's rows and frames are."""

    index: int
    length: int
    data_file: str  # path relative to root
    # video key → (path relative to root, time of the episode's first frame in that file)
    videos: dict[str, tuple[str, float]]


def _v21_episodes(layout: LeRobotLayout, video_keys: Sequence[str]) -> list[EpisodeRef]:
    path = layout.path("meta/episodes.jsonl")
    refs = []
    for row in _read_jsonl(path, layout.name):
        for k in ("episode_index", "length"):
            if k not in row:
                raise DataValidationError(f"{where(layout.name, file=path)}: a row lacks {k!r}")
        e = int(row["episode_index"])
        fields = dict(episode_index=e, episode_chunk=e // layout.chunks_size)
        videos = {}
        for key in video_keys:
            videos[key] = (_video_path(layout, key, fields), 0.0)
        refs.append(EpisodeRef(e, int(row["length"]), layout.data_path.format(**fields), videos))
    return refs


def _video_path(layout: LeRobotLayout, key: str, fields: Mapping[str, int]) -> str:
    if not layout.video_path:
        raise DataValidationError(
            f"{where(layout.name, key=key, file=layout.path('meta/info.json'))}: the feature is a "
            f"video but info.json has no video_path"
        )
    return layout.video_path.format(video_key=key, **fields)


def _v30_episodes(layout: LeRobotLayout, video_keys: Sequence[str]) -> list[EpisodeRef]:
    files = sorted(glob.glob(layout.path("meta/episodes/**/*.parquet"), recursive=True))
    if not files:
        raise DataValidationError(
            f"{where(layout.name, file=layout.path('meta/episodes'))}: no episode metadata "
            f"Parquet files (meta/episodes/chunk-*/file-*.parquet)"
        )
    need = [
        "episode_index",
        "length",
        "dataset_from_index",
        "dataset_to_index",
        "data/chunk_index",
        "data/file_index",
    ]
    for key in video_keys:
        need += [
            f"videos/{key}/chunk_index",
            f"videos/{key}/file_index",
            f"videos/{key}/from_timestamp",
        ]
    refs = []
    for path in files:
        table = _read_parquet(path, layout.name, columns=need)
        cols = {c: table.column(c).to_numpy() for c in need}
        for i, e in enumerate(cols["episode_index"]):
            length = int(cols["length"][i])
            span = int(cols["dataset_to_index"][i]) - int(cols["dataset_from_index"][i])
            if span != length:
                raise DataValidationError(
                    f"{where(layout.name, int(e), file=path)}: length {length} but "
                    f"dataset_to_index − dataset_from_index = {span}"
                )
            data = layout.data_path.format(
                chunk_index=int(cols["data/chunk_index"][i]),
                file_index=int(cols["data/file_index"][i]),
            )
            videos = {}
            for key in video_keys:
                fields = dict(
                    chunk_index=int(cols[f"videos/{key}/chunk_index"][i]),
                    file_index=int(cols[f"videos/{key}/file_index"][i]),
                )
                videos[key] = (
                    _video_path(layout, key, fields),
                    float(cols[f"videos/{key}/from_timestamp"][i]),
                )
            refs.append(EpisodeRef(int(e), length, data, videos))
    return refs


def list_episodes(layout: LeRobotLayout, video_keys: Sequence[str] = ()) -> list[EpisodeRef]:
    """Every episode of the dataset in episode order, checked against ``total_episodes``."""
    reader = _v21_episodes if layout.version == "v2.1" else _v30_episodes
    refs = sorted(reader(layout, video_keys), key=lambda r: r.index)
    indices = [r.index for r in refs]
    if len(set(indices)) != len(indices):
        raise DataValidationError(f"{where(layout.name)}: duplicate episode_index in the metadata")
    if layout.total_episodes >= 0 and len(refs) != layout.total_episodes:
        raise DataValidationError(
            f"{where(layout.name, file=layout.path('meta/info.json'))}: total_episodes "
            f"{layout.total_episodes}, the episode metadata lists {len(refs)}"
        )
    return refs


def load_tasks(layout: LeRobotLayout) -> dict[int, str]:
    """task_index → instruction (``meta/tasks.jsonl`` in v2.1, ``meta/tasks.parquet`` in v3.0,
    whose task string is the DataFrame index LeRobot writes as column ``task``)."""
    if layout.version == "v2.1":
        path = layout.path("meta/tasks.jsonl")
        rows = _read_jsonl(path, layout.name)
        if not all("task_index" in r and "task" in r for r in rows):
            raise DataValidationError(
                f"{where(layout.name, file=path)}: every row needs 'task_index' and 'task'"
            )
        return {int(r["task_index"]): str(r["task"]) for r in rows}
    path = layout.path("meta/tasks.parquet")
    table = _read_parquet(path, layout.name)
    text = "task" if "task" in table.column_names else "__index_level_0__"
    if "task_index" not in table.column_names or text not in table.column_names:
        raise DataValidationError(
            f"{where(layout.name, file=path)}: expected columns 'task_index' and 'task', found "
            f"{table.column_names}"
        )
    cols = table.to_pydict()
    return {int(i): str(t) for i, t in zip(cols["task_index"], cols[text])}


def split_range(layout: LeRobotLayout, split: str) -> range:
    """``splits[split]`` ("first:end") as a range of episode indices."""
    if split not in layout.splits:
        raise DataValidationError(
            f"{where(layout.name, file=layout.path('meta/info.json'))}: no split {split!r}; "
            f"splits: {sorted(layout.splits)}"
        )
    try:
        lo, hi = (int(x) for x in layout.splits[split].split(":"))
    except ValueError:
        raise DataValidationError(
            f"{where(layout.name, file=layout.path('meta/info.json'))}: split {split!r} is "
            f"{layout.splits[split]!r}, expected 'first:end'"
        ) from None
    return range(lo, hi)


# --------------------------------------------------------------------------- mapping
def default_mapping(layout: LeRobotLayout) -> dict[str, Any]:
    """The mapping used without ``--mapping``: one third-person camera → ``primary`` and a
    camera whose key contains ``wrist`` → ``wrist``; ``action`` of 7 values = 6 arm deltas +
    gripper (1 = open, used as is); ``observation.state`` → proprio; the task → instruction.
    Anything else (several third-person cameras, another action size) raises: write a mapping."""
    cams = sorted(k for k, ft in layout.features.items() if ft.get("dtype") in IMAGE_DTYPES)
    wrist = [k for k in cams if "wrist" in k.lower()]
    third = [k for k in cams if k not in wrist]
    loc = f"{where(layout.name, file=layout.path('meta/info.json'))}: no --mapping given and"
    if len(third) != 1 or len(wrist) > 1:
        raise DataValidationError(
            f"{loc} the cameras {cams} do not name one third-person and at most one wrist view; "
            f"write a mapping with 'images'"
        )
    action = layout.features.get("action", {})
    if list(action.get("shape") or []) != [7]:
        raise DataValidationError(
            f"{loc} 'action' has shape {action.get('shape')}, the default mapping needs 7 "
            f"(6 arm deltas + gripper); write a mapping with 'arm' and 'gripper'"
        )
    mapping: dict[str, Any] = {
        "images": {"primary": third[0], **({"wrist": wrist[0]} if wrist else {})},
        "arm": ["action[:6]"],
        "gripper": "action[6]",
    }
    if "observation.state" in layout.features:
        mapping["proprio"] = ["observation.state"]
    return mapping


def _field_width(field: Field, shape: Sequence[int]) -> int:
    width = int(np.prod(shape)) if shape else 1
    if field.index is None:
        return width
    if isinstance(field.index, int):
        return 1 if -width <= field.index < width else 0
    return len(range(width)[field.index])


def mapping_spec(
    name: str, mapping: Mapping[str, Any] | None, layout: LeRobotLayout, *, source: str = ""
) -> DatasetSpec:
    """A LeRobot mapping (DatasetSpec fields over LeRobot feature names) → a checked spec.

    ``language`` defaults to ``"task"``. Every field must name a feature of ``info.json`` of a
    numeric dtype, images a ``video`` / ``image`` feature, and the arm must give 6 values, the
    gripper 1 and a differencing field 6 — checked against the declared shapes before any file
    is read."""
    d = dict(mapping) if mapping is not None else default_mapping(layout)
    d.setdefault("name", name)
    d.setdefault("language", TASK_FIELD)
    spec = DatasetSpec.from_dict(d)
    loc = f"{where(name)} mapping{f' {source!r}' if source else ''}"
    feats = layout.features
    for view, key in spec.images.items():
        if key not in feats or feats[key].get("dtype") not in IMAGE_DTYPES:
            cams = sorted(k for k, ft in feats.items() if ft.get("dtype") in IMAGE_DTYPES)
            raise DataValidationError(
                f"{loc}: images[{view!r}] = {key!r} is not a video/image feature of "
                f"info.json; cameras: {cams}"
            )
        layout.frame_shape(key)
    for table in ("depth", "depth_mask", "intrinsics", "extrinsics"):
        if getattr(spec, table):
            raise DataValidationError(f"{loc}: {table!r} is not supported for LeRobot datasets")

    def width(expr: str, role: str) -> int:
        f = Field.parse(expr)
        if f.kind in ("zeros", "ones"):
            return f.size
        if len(f.path) != 1:
            raise DataValidationError(
                f"{loc}: {role} field {expr!r}: LeRobot features are flat column names "
                f"(e.g. 'observation.state'), not paths"
            )
        if f.key == TASK_FIELD and role == "language":
            return 1
        if f.key not in feats:
            raise DataValidationError(
                f"{loc}: {role} field {expr!r}: no feature {f.key!r} in info.json; features: "
                f"{sorted(feats)}"
            )
        dtype = feats[f.key].get("dtype")
        if role == "language":
            raise DataValidationError(
                f"{loc}: language {expr!r}: a LeRobot instruction is the {TASK_FIELD!r} of "
                f"each row (meta/tasks), or '' for none"
            )
        if dtype not in NUMERIC_DTYPES:
            raise DataValidationError(
                f"{loc}: {role} field {expr!r}: feature {f.key!r} has dtype {dtype!r}, "
                f"expected a numeric one"
            )
        w = _field_width(f, feats[f.key].get("shape") or [1])
        if w == 0:
            raise DataValidationError(
                f"{loc}: {role} field {expr!r} selects nothing from {f.key!r} of shape "
                f"{feats[f.key].get('shape')}"
            )
        if f.kind == "quat2euler":
            if w != 4:
                raise DataValidationError(
                    f"{loc}: {role} field {expr!r} selects {w} values, quat2euler needs 4"
                )
            return 3
        return w

    arm = sum(width(e, "arm") for e in spec.arm)
    if arm != 6:
        raise DataValidationError(
            f"{loc}: arm fields {list(spec.arm)} give {arm} values, expected 6 "
            f"(delta xyz + delta roll-pitch-yaw)"
        )
    if not spec.gripper.startswith("const:") and width(spec.gripper, "gripper") != 1:
        raise DataValidationError(f"{loc}: gripper field {spec.gripper!r} gives more than 1 value")
    for e in spec.proprio:
        width(e, "proprio")
    if spec.relabel_arm_from_state and width(spec.relabel_arm_from_state, "differencing") != 6:
        raise DataValidationError(
            f"{loc}: relabel_arm_from_state {spec.relabel_arm_from_state!r} must give 6 values"
        )
    if spec.language:
        width(spec.language, "language")
    return spec


def _numeric_columns(spec: DatasetSpec) -> list[str]:
    exprs = list(spec.arm) + list(spec.proprio)
    if not spec.gripper.startswith("const:"):
        exprs.append(spec.gripper)
    if spec.relabel_arm_from_state:
        exprs.append(spec.relabel_arm_from_state)
    keys = {Field.parse(e).key for e in exprs if Field.parse(e).kind in ("key", "quat2euler")}
    return sorted(keys)


# --------------------------------------------------------------------------- parquet rows
def _column_array(column, *, declared: Sequence[int], at: str):
    """A (possibly nested-list) Arrow column → (N, *declared) numpy array, checking that every
    row has the declared shape (a scalar column matches a declared shape of (1,))."""
    import pyarrow as pa
    import pyarrow.compute as pc

    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    n = len(arr)
    if arr.null_count:
        raise DataValidationError(f"{at}: {arr.null_count} of {n} rows are null")
    dims = []
    while (
        pa.types.is_list(arr.type)
        or pa.types.is_large_list(arr.type)
        or pa.types.is_fixed_size_list(arr.type)
    ):
        lengths = np.unique(pc.list_value_length(arr).to_numpy(zero_copy_only=False))
        if lengths.size > 1:
            raise DataValidationError(
                f"{at}: rows have different lengths {lengths.tolist()}, info.json declares "
                f"shape {tuple(declared)}"
            )
        dims.append(int(lengths[0]) if lengths.size else 0)
        arr = arr.flatten()
    got = tuple(dims) or (1,)
    if got != tuple(int(s) for s in declared):
        raise DataValidationError(
            f"{at}: rows have shape {got}, info.json declares {tuple(declared)}"
        )
    values = arr.to_numpy(zero_copy_only=False)
    if values.dtype.kind not in "biuf":
        raise DataValidationError(f"{at}: expected numbers, found Arrow type {arr.type}")
    return values.reshape(n, *got)


class _DataFiles:
    """Reads the rows of one episode; keeps the last v3.0 data file's columns (episodes of one
    file are consecutive, so each file is read once)."""

    def __init__(self, layout: LeRobotLayout, columns: Sequence[str]):
        self.layout, self.columns = layout, list(columns)
        self._path, self._table = None, None

    def rows(self, ref: EpisodeRef):
        import pyarrow.compute as pc

        path = self.layout.path(ref.data_file)
        if path != self._path:
            self._path, self._table = None, None  # a failed read keeps nothing stale
            self._table = _read_parquet(path, self.layout.name, ref.index, self.columns)
            self._path = path
        table = self._table
        if self.layout.version == "v3.0":
            table = table.filter(pc.equal(table["episode_index"], ref.index))
        if table.num_rows != ref.length:
            raise DataValidationError(
                f"{where(self.layout.name, ref.index, file=path)}: {table.num_rows} Parquet rows, "
                f"the episode metadata says length {ref.length}"
            )
        return table, path


# --------------------------------------------------------------------------- video
def decode_video_frames(
    path: str,
    times: np.ndarray,
    *,
    tolerance_s: float,
    transform: Callable[[np.ndarray], Any],
    at: str,
) -> list[Any]:
    """The frames of ``path`` shown at ``times`` (seconds from the file's start), each passed
    through ``transform`` as an (H, W, 3) uint8 array right after decoding (so an episode is
    held encoded, not as raw pixels). A time without a decoded frame within ``tolerance_s``
    raises — in particular a video shorter than the episode's rows."""
    import av

    if not os.path.exists(path):
        raise DataCorruptionError(f"{at}: video file missing")
    times = np.asarray(times, np.float64)
    out: list[Any] = []
    last = None
    for seek in (times[0] > tolerance_s, False):  # from the file start if seeking overshot
        out, last, j = [], None, 0
        try:
            with av.open(path) as container:
                if not container.streams.video:
                    raise DataCorruptionError(f"{at}: the file has no video stream")
                stream = container.streams.video[0]
                if seek:
                    target = max(times[0] - tolerance_s, 0.0)
                    container.seek(int(target / stream.time_base), stream=stream, backward=True)
                for frame in container.decode(stream):
                    if frame.pts is None:
                        continue
                    t = float(frame.pts * stream.time_base)
                    last = t
                    if t < times[j] - tolerance_s:
                        continue
                    if t > times[j] + tolerance_s:
                        break  # the frame of times[j] is missing
                    out.append(transform(frame.to_ndarray(format="rgb24")))
                    j += 1
                    if j == len(times):
                        return out
        except av.error.FFmpegError as e:
            raise DataCorruptionError(f"{at}: unreadable video: {e}") from e
        if not (seek and not out and last is not None and last > times[0]):
            break
    have = "no frame" if last is None else f"the last decoded frame at {last:.4f} s"
    raise DataValidationError(
        f"{at}: no video frame within {tolerance_s} s of t = {times[len(out)]:.4f} s "
        f"(row {len(out)} of {len(times)}; {have}): the video is shorter than its Parquet rows "
        f"or has a gap"
    )


# --------------------------------------------------------------------------- one episode
def read_episode(
    layout: LeRobotLayout,
    ref: EpisodeRef,
    spec: DatasetSpec,
    tasks: Mapping[int, str],
    data: _DataFiles,
    *,
    tolerance_s: float,
    frame_encoder: Callable[[np.ndarray], tuple[str, bytes, tuple[int, ...]]],
) -> StandardEpisode:
    """One episode → :class:`StandardEpisode` with frames already encoded by ``frame_encoder``."""
    name = layout.name
    table, path = data.rows(ref)
    n = table.num_rows
    if n == 0:
        raise DataValidationError(f"{where(name, ref.index, file=path)}: empty episode (0 rows)")
    stamps = _column_array(
        table["timestamp"], declared=(1,), at=where(name, ref.index, "timestamp", file=path)
    )[:, 0].astype(np.float64)
    gaps = np.flatnonzero(np.abs(np.diff(stamps) - 1.0 / layout.fps) > tolerance_s)
    if gaps.size:
        g = int(gaps[0])
        raise DataValidationError(
            f"{where(name, ref.index, 'timestamp', file=path)}: timestamp gap between rows {g} and "
            f"{g + 1}: {stamps[g]:.6f} s → {stamps[g + 1]:.6f} s, expected 1/fps = "
            f"{1.0 / layout.fps:.6f} s apart (± {tolerance_s} s)"
        )
    steps: dict[str, Any] = {"is_first": np.arange(n) == 0, "observation": {}}
    for key in _numeric_columns(spec):
        steps[key] = _column_array(
            table[key],
            declared=layout.features[key].get("shape") or [1],
            at=where(name, ref.index, key, file=path),
        )
    if spec.language:
        task_index = _column_array(
            table["task_index"], declared=(1,), at=where(name, ref.index, "task_index", file=path)
        )[:, 0]
        unknown = sorted(set(task_index.tolist()) - set(tasks))
        if unknown:
            raise DataValidationError(
                f"{where(name, ref.index, 'task_index', file=path)}: task indices {unknown[:5]} are "
                f"not in the tasks table ({len(tasks)} tasks)"
            )
        steps[TASK_FIELD] = np.asarray([tasks[int(i)] for i in task_index], dtype=object)
    formats = {}
    for view, key in spec.images.items():
        if layout.features[key]["dtype"] == "video":
            video, t0 = ref.videos[key]
            loc = where(name, ref.index, key, file=layout.path(video))
            check = _shape_checked(frame_encoder, layout.frame_shape(key), loc)
            frames = decode_video_frames(
                layout.path(video), t0 + stamps, tolerance_s=tolerance_s, transform=check, at=loc
            )
        else:
            loc = where(name, ref.index, key, file=path)
            check = _shape_checked(frame_encoder, layout.frame_shape(key), loc)
            frames = [check(a) for a in _image_column(table[key], loc)]
        formats[view] = frames[0][0]  # one encoder: every frame has the same format
        steps["observation"][key] = [f[1] for f in frames]
    return standardize_episode(steps, spec, episode=ref.index, image_formats=formats)


def _shape_checked(encoder: Callable, want: tuple[int, ...], at: str) -> Callable:
    def check(arr: np.ndarray):
        if arr.shape != want:
            raise DataValidationError(f"{at}: frames are {arr.shape}, info.json declares {want}")
        return encoder(arr)

    return check


def _image_column(column, at: str) -> list[np.ndarray]:
    """A LeRobot ``image`` feature (Arrow struct {bytes, path} of embedded PNG/JPEG) → arrays."""
    import io

    from PIL import Image

    out = []
    for i, cell in enumerate(column.to_pylist()):
        blob = cell.get("bytes") if isinstance(cell, dict) else None
        if not blob:
            raise DataValidationError(f"{at}: row {i} has no embedded image bytes")
        with Image.open(io.BytesIO(blob)) as im:
            out.append(np.asarray(im.convert("RGB")))
    return out


# --------------------------------------------------------------------------- resume cache
class _ResumeCache:
    """Finished episodes of an interrupted conversion, one ``episode_<index>.rec`` each (the
    store's record packing), written atomically; valid only for the same fingerprint."""

    def __init__(self, out: str, name: str, split: str, fingerprint: str):
        self.dir = os.path.join(out, name, f".{split}{RESUME_SUFFIX}")
        manifest = os.path.join(self.dir, "resume.json")
        if os.path.isdir(self.dir):
            try:
                with open(manifest) as f:
                    same = json.load(f).get("fingerprint") == fingerprint
            except (OSError, ValueError):
                same = False
            if not same:
                print(
                    f"{where(name, split=split)}: the resume cache {self.dir!r} was made from "
                    f"other inputs or settings; starting over",
                    file=sys.stderr,
                )
                shutil.rmtree(self.dir)
        os.makedirs(self.dir, exist_ok=True)
        if not os.path.exists(manifest):
            self._atomic(manifest, json.dumps({"fingerprint": fingerprint}).encode())

    def _file(self, index: int) -> str:
        return os.path.join(self.dir, f"episode_{index:09d}.rec")

    @staticmethod
    def _atomic(path: str, blob: bytes) -> None:
        with open(path + ".tmp", "wb") as f:
            f.write(blob)
            f.flush()
            os.fsync(f.fileno())
        os.replace(path + ".tmp", path)

    def has(self, index: int) -> bool:
        return os.path.exists(self._file(index))

    def put(self, index: int, ep: StandardEpisode) -> None:
        fields: dict[str, tuple[str, bytes, tuple[int, ...] | None]] = {
            "action": ("f32", ep.action.astype(np.float32).tobytes(), ep.action.shape),
            "proprio": ("f32", ep.proprio.astype(np.float32).tobytes(), ep.proprio.shape),
            "language": ("utf8", ep.language.encode(), None),
        }
        for view, frames in ep.images.items():
            fmt = ep.image_formats[view]
            for t, blob in enumerate(frames):
                fields[f"image/{view}/{t}"] = (fmt, bytes(blob), None)
        self._atomic(self._file(index), pack_record(fields))

    def get(self, index: int) -> StandardEpisode:
        with open(self._file(index), "rb") as f:
            rec = unpack_record(f.read())
        arr = {
            k: np.frombuffer(bytes(rec[k][1]), np.float32).reshape(rec[k][2])
            for k in ("action", "proprio")
        }
        images: dict[str, list[bytes]] = {}
        formats: dict[str, str] = {}
        for key, (fmt, payload, _) in rec.items():
            if key.startswith("image/"):
                _, view, t = key.split("/")
                images.setdefault(view, []).append((int(t), bytes(payload)))
                formats[view] = fmt
        return StandardEpisode(
            images={v: [b for _, b in sorted(fr)] for v, fr in images.items()},
            image_formats=formats,
            action=arr["action"].copy(),
            proprio=arr["proprio"].copy(),
            language=bytes(rec["language"][1]).decode(),
        )

    def remove(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)


# --------------------------------------------------------------------------- conversion
def load_mapping(path: str | None) -> dict[str, Any] | None:
    """A mapping JSON file → dict (``None`` → the default mapping)."""
    if path is None:
        return None
    value = _read_json(path, "mapping")
    if not isinstance(value, dict):
        raise DataValidationError(f"mapping file {path!r}: expected a JSON object")
    return value


def convert_lerobot(
    root: str | os.PathLike,
    name: str,
    out: str | os.PathLike,
    *,
    mapping: Mapping[str, Any] | str | None = None,
    splits: Sequence[str] | None = None,
    tolerance_s: float = DEFAULT_TOLERANCE_S,
    max_episodes: int | None = None,
    image_encoding: str = "source",
    image_size: Sequence[int] | None = None,
    jpeg_quality: int = 95,
    progress: bool = True,
) -> dict[str, dict]:
    """Converts every (or the given) split of a local LeRobot v2.1 / v3.0 dataset.

    ``mapping``: a dict or a JSON file path (see the module docstring; ``None`` →
    :func:`default_mapping`). Video frames are stored as PNG with ``image_encoding="source"``
    (lossless w.r.t. the decoded video), else as ``jpeg`` / ``png`` / ``raw``; ``image_size``
    resizes them first. Returns ``{split: meta}``; each meta also has ``resumed_episodes`` (taken
    from the resume cache of an interrupted run) and ``mapping``."""
    root, out = os.fspath(root), os.fspath(out)
    source = mapping if isinstance(mapping, str) else ""
    if isinstance(mapping, str):
        mapping = load_mapping(mapping)
    layout = open_layout(root, name)
    spec = mapping_spec(name, mapping, layout, source=source)
    video_keys = sorted(k for k in spec.images.values() if layout.features[k]["dtype"] == "video")
    refs = {r.index: r for r in list_episodes(layout, video_keys)}
    tasks = load_tasks(layout) if spec.language else {}
    columns = ["timestamp", "episode_index", *_numeric_columns(spec)]
    columns += [k for k in spec.images.values() if layout.features[k]["dtype"] == "image"]
    if spec.language:
        columns.append("task_index")
    data = _DataFiles(layout, sorted(set(columns)))
    size = tuple(int(s) for s in image_size) if image_size else None
    target = "png" if image_encoding == "source" else image_encoding

    def frame_encoder(arr: np.ndarray):
        return encode_image(arr, "raw", target, jpeg_quality, size)

    done = []  # (split, episodes, cache, episodes taken from the cache)
    for split in splits or sorted(layout.splits):
        wanted = list(split_range(layout, split))[:max_episodes]
        absent = [e for e in wanted if e not in refs]
        if absent:
            raise DataValidationError(
                f"{where(name, absent[0], file=layout.path('meta/info.json'))}: split {split!r} "
                f"({layout.splits[split]}) includes episodes {absent[:5]} that the episode "
                f"metadata does not list"
            )
        fingerprint = hashlib.sha256(
            json.dumps(
                [
                    layout.info_sha,
                    spec.to_dict(),
                    target,
                    size,
                    jpeg_quality,
                    tolerance_s,
                    [(e, refs[e].length, refs[e].data_file, refs[e].videos) for e in wanted],
                ],
                sort_keys=True,
                default=str,
            ).encode()
        ).hexdigest()[:16]
        cache = _ResumeCache(out, name, split, fingerprint)
        resumed = 0
        for e in progress_bar(wanted, len(wanted), f"{name}/{split}", progress):
            if cache.has(e):
                resumed += 1
            else:
                ep = read_episode(
                    layout,
                    refs[e],
                    spec,
                    tasks,
                    data,
                    tolerance_s=tolerance_s,
                    frame_encoder=frame_encoder,
                )
                cache.put(e, ep)
        done.append((split, wanted, cache, resumed))
    # every split is converted: write the stores (frames copied from the caches) and publish
    # them only once all are written, as the RLDS converter does
    metas = {}
    encoding = "raw" if target == "raw" else "source"
    with publish_together() as writers:
        for split, wanted, cache, resumed in done:
            writer = StoreWriter(
                out,
                name,
                split,
                spec={
                    **spec.to_dict(),
                    "source_format": f"lerobot {layout.version}",
                    "fps": layout.fps,
                },
                image_encoding=encoding,
                source=os.path.abspath(layout.root),
            )
            writers.append(writer)
            for e in wanted:
                ep = cache.get(e)
                if encoding == "raw":
                    ep.images = {
                        v: np.stack([np.frombuffer(b, np.uint8) for b in frames]).reshape(
                            len(frames), *layout.frame_shape(spec.images[v])
                        )
                        for v, frames in ep.images.items()
                    }
                writer.add_episode(ep, episode=e)
            meta = writer.close(publish=False)
            metas[split] = {**meta, "resumed_episodes": resumed, "mapping": spec.to_dict()}
    for _, _, cache, _ in done:
        cache.remove()
    return metas


# --------------------------------------------------------------------------- CLI
def run_subcommand(args, **common) -> dict[str, dict[str, dict]]:
    """``python -m falcon_jax.data.ingest lerobot``: ``{name: {split: meta}}``."""
    return {
        args.name: convert_lerobot(
            args.root,
            args.name,
            args.out,
            mapping=args.mapping,
            splits=args.split,
            tolerance_s=args.tolerance_s,
            max_episodes=args.max_episodes,
            **common,
        )
    }


def add_subcommand(sub, parents: Sequence[argparse.ArgumentParser]) -> None:
    """The ``lerobot`` subcommand of ``python -m falcon_jax.data.ingest`` (``parents``: the
    options it shares with the other sources)."""
    p = sub.add_parser("lerobot", parents=parents, help="a local LeRobot v2.1 / v3.0 dataset")
    p.add_argument("--root", required=True, help="the dataset directory (meta/, data/, videos/)")
    p.add_argument("--name", required=True, help="dataset name in the store")
    p.add_argument(
        "--mapping",
        default=None,
        help="JSON mapping of LeRobot features to views / arm / gripper / proprio "
        "(docs/data.md); default: one camera (+ a wrist camera), a 7-D action",
    )
    p.add_argument("--tolerance_s", type=float, default=DEFAULT_TOLERANCE_S)
    p.set_defaults(run=run_subcommand)

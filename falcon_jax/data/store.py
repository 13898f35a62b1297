"""The random-access episode store: what RLDS is converted into once, and what grain reads.

One directory per (dataset, split)::

    <root>/<dataset>/<split>/
        meta.json              counts, views, encodings, image shapes, spec + content hashes
        episodes.npy           (E, 2) int64: first frame row, number of frames
        language.json          E instructions
        action.npy             (N, 7) float32 standardised actions (memory-mapped)
        proprio.npy            (N, P) float32 (memory-mapped)
        intrinsics_<view>.npy  (N, 3, 3) float32, optional
        extrinsics_<view>.npy  (N, 3, 4) float32, optional
        frames.array_record    N records, one per frame: the encoded images of every view
                               (+ zlib float32 depth and packed depth mask)

Why this split: actions and proprio of every dataset fit in a few hundred MB, are needed for
whole chunks (C future steps) and for the statistics pass, and are shared between grain worker
processes through the page cache when memory-mapped. Images are the bulk and are only needed for
the T history frames of a sample, so they live in ArrayRecord (random access by row, parallel
reads) in their source encoding. Episodes are (start, length) ranges into the frame rows, so
overlapping language segments (CALVIN) reference frames without duplicating them.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import shutil
import struct
import tempfile
import uuid
import zlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from falcon_jax.data.errors import DataCorruptionError, DataValidationError, where
from falcon_jax.data.transforms import StandardEpisode

FORMAT_VERSION = 1
IMAGE_ENCODINGS = ("source", "jpeg", "png", "raw")
# a conversion in progress writes into the hidden sibling ``.<split>.partial-*``
PARTIAL_MARK = ".partial-"
FRAMES_FILE = "frames.array_record"
# meta.json keys the reader relies on (a store missing one is rejected, never defaulted)
META_KEYS = (
    "format_version",
    "name",
    "split",
    "num_episodes",
    "num_frames",
    "views",
    "depth_views",
    "image_shapes",
    "image_formats",
    "camera_arrays",
    "action_dim",
    "proprio_dim",
)


# --------------------------------------------------------------------------- record packing
def pack_record(fields: Mapping[str, tuple[str, bytes, tuple[int, ...] | None]]) -> bytes:
    """{name: (format, payload, shape)} → one byte string (JSON header + payloads)."""
    header, blobs, offset = {}, [], 0
    for name, (fmt, payload, shape) in fields.items():
        header[name] = [fmt, offset, len(payload), list(shape) if shape is not None else None]
        blobs.append(payload)
        offset += len(payload)
    head = json.dumps(header, separators=(",", ":")).encode()
    return struct.pack("<I", len(head)) + head + b"".join(blobs)


def unpack_record(blob: bytes) -> dict[str, tuple[str, memoryview, tuple[int, ...] | None]]:
    (n,) = struct.unpack_from("<I", blob, 0)
    header = json.loads(blob[4 : 4 + n])
    body = memoryview(blob)[4 + n :]
    return {
        k: (fmt, body[off : off + ln], tuple(shape) if shape is not None else None)
        for k, (fmt, off, ln, shape) in header.items()
    }


def encode_image(
    img: Any,
    source_format: str,
    encoding: str,
    quality: int = 95,
    resize: tuple[int, int] | None = None,
) -> tuple[str, bytes, tuple[int, ...]]:
    """One frame → (format, payload, shape) in the store's encoding."""
    from PIL import Image

    if encoding == "source" and resize is None:
        if source_format in ("jpeg", "png"):
            arr_shape = _encoded_shape(img)
            return source_format, bytes(img), arr_shape
        encoding = "png"
    arr = decode_image(source_format, img) if source_format != "raw" else np.asarray(img)
    if resize is not None and arr.shape[:2] != tuple(resize):
        arr = np.asarray(Image.fromarray(arr).resize((resize[1], resize[0]), Image.BICUBIC))
    if encoding == "raw":
        return "raw", np.ascontiguousarray(arr, np.uint8).tobytes(), arr.shape
    fmt = "jpeg" if encoding in ("jpeg",) else "png"
    if encoding == "source":
        fmt = source_format if source_format in ("jpeg", "png") else "png"
    buf = io.BytesIO()
    Image.fromarray(arr).save(
        buf,
        format="JPEG" if fmt == "jpeg" else "PNG",
        **({"quality": quality} if fmt == "jpeg" else {}),
    )
    return fmt, buf.getvalue(), arr.shape


def _encoded_shape(blob: bytes) -> tuple[int, ...]:
    from PIL import Image

    with Image.open(io.BytesIO(bytes(blob))) as im:
        return (im.height, im.width, 3)


def decode_image(fmt: str, payload: Any, shape: Sequence[int] | None = None) -> np.ndarray:
    """A stored frame → (H, W, 3) uint8."""
    if fmt == "raw":
        return np.frombuffer(payload, np.uint8).reshape(shape)
    from PIL import Image

    with Image.open(io.BytesIO(bytes(payload))) as im:
        return np.asarray(im.convert("RGB"))


# --------------------------------------------------------------------------- writer
class _NpyAppender:
    """Streams rows of a fixed trailing shape to disk, then publishes a ``.npy`` — conversion
    memory stays O(1) in the number of frames (DROID has 27 M)."""

    def __init__(self, path: str, dtype=np.float32):
        self.path, self.dtype = path, np.dtype(dtype)
        self._tmp = open(path + ".part", "wb")
        self.rows, self.shape = 0, None

    def append(self, arr: np.ndarray) -> None:
        arr = np.ascontiguousarray(arr, self.dtype)
        if self.shape is None:
            self.shape = arr.shape[1:]
        elif arr.shape[1:] != self.shape:
            raise DataValidationError(
                f"{os.path.basename(self.path)}: rows of shape {arr.shape[1:]} after {self.shape}"
            )
        self._tmp.write(arr.tobytes())
        self.rows += arr.shape[0]

    def close(self) -> None:
        self._tmp.close()
        header = {
            "descr": np.lib.format.dtype_to_descr(self.dtype),
            "fortran_order": False,
            "shape": (self.rows, *(self.shape or ())),
        }
        with open(self.path, "wb") as out, open(self.path + ".part", "rb") as src:
            np.lib.format.write_array_header_1_0(out, header)
            while chunk := src.read(1 << 24):
                out.write(chunk)
        os.remove(self.path + ".part")

    def abort(self) -> None:
        self._tmp.close()


class StoreWriter:
    """Writes one (dataset, split) directory; :meth:`close` publishes it, :meth:`abort` drops it.

    Everything is written into a hidden sibling ``<root>/<dataset>/.<split>.partial-*`` and
    renamed to ``<root>/<dataset>/<split>`` only once complete (``meta.json`` included), so a
    failed or interrupted conversion never leaves a store that looks complete and never
    replaces a good one. Used as a context manager, an exception inside the block aborts::

        with StoreWriter(root, name, split, spec=spec) as writer:
            writer.add_episode(ep, episode=0)
            meta = writer.close()
    """

    def __init__(
        self,
        root: str | os.PathLike,
        name: str,
        split: str,
        *,
        spec: Mapping | None,
        image_encoding: str = "source",
        jpeg_quality: int = 95,
        image_size: tuple[int, int] | None = None,
        source: str = "",
    ):
        from array_record.python.array_record_module import ArrayRecordWriter

        if image_encoding not in IMAGE_ENCODINGS:
            raise DataValidationError(
                f"image_encoding {image_encoding!r} unknown; expected one of {IMAGE_ENCODINGS}"
            )
        self.dir = store_path(root, name, split)  # where the finished store is published
        os.makedirs(os.path.dirname(self.dir), exist_ok=True)
        self._work = tempfile.mkdtemp(
            prefix=f".{split}{PARTIAL_MARK}", dir=os.path.dirname(self.dir)
        )
        self._state = "open"  # → "finished" (written, hidden) → "published" | "aborted"
        self.name, self.split, self.spec, self.source = name, split, dict(spec or {}), source
        self.image_encoding, self.jpeg_quality = image_encoding, jpeg_quality
        self.image_size = tuple(image_size) if image_size else None
        self._cams: dict[str, _NpyAppender] = {}
        self._writer = self._actions = self._proprio = None
        try:
            self._writer = ArrayRecordWriter(os.path.join(self._work, FRAMES_FILE), "group_size:1")
            self._actions = _NpyAppender(os.path.join(self._work, "action.npy"))
            self._proprio = _NpyAppender(os.path.join(self._work, "proprio.npy"))
        except BaseException:
            self.abort()
            raise
        self._episodes: list[tuple[int, int]] = []
        self._language: list[str] = []
        self._frames = 0
        self._views: list[str] | None = None
        self._depth_views: list[str] = []
        self._image_shapes: dict[str, list[int]] = {}
        self._formats: dict[str, str] = {}
        self._hash = hashlib.sha256()

    def add_frames(self, ep: StandardEpisode, *, episode: Any) -> int:
        """Appends the frames of ``ep``; returns the row of its first frame."""
        n = len(ep)
        views = sorted(ep.images)
        if self._views is None:
            self._views, self._depth_views = views, sorted(ep.depth)
            self._proprio_dim = ep.proprio.shape[1]
            self._cam_keys = sorted(
                [f"intrinsics_{v}" for v in ep.intrinsics]
                + [f"extrinsics_{v}" for v in ep.extrinsics]
            )
        else:
            if views != self._views or sorted(ep.depth) != self._depth_views:
                raise DataValidationError(
                    f"{where(self.name, episode, split=self.split)}: camera views "
                    f"{views} / depth {sorted(ep.depth)} differ from the first episode's "
                    f"{self._views} / {self._depth_views}"
                )
            if ep.proprio.shape[1] != self._proprio_dim:
                raise DataValidationError(
                    f"{where(self.name, episode, 'proprio', split=self.split)}: proprio has "
                    f"{ep.proprio.shape[1]} dims, the first episode had {self._proprio_dim}"
                )
        start = self._frames
        for t in range(n):
            fields = {}
            for v in views:
                img = ep.images[v][t]
                fmt, payload, shape = encode_image(
                    img,
                    ep.image_formats[v],
                    self.image_encoding,
                    self.jpeg_quality,
                    self.image_size,
                )
                fields[f"image/{v}"] = (fmt, payload, shape)
                if v not in self._image_shapes:
                    self._image_shapes[v], self._formats[v] = list(shape), fmt
                elif list(shape) != self._image_shapes[v]:
                    raise DataValidationError(
                        f"{where(self.name, episode, 'observation/' + v, split=self.split)}: "
                        f"frame {t} has shape {tuple(shape)}, earlier frames "
                        f"{tuple(self._image_shapes[v])}"
                    )
            for v, depth in ep.depth.items():
                d = np.ascontiguousarray(depth[t], np.float32)
                fields[f"depth/{v}"] = ("zf32", zlib.compress(d.tobytes(), 1), d.shape)
                if v in ep.depth_mask:
                    m = np.asarray(ep.depth_mask[v][t], bool)
                    fields[f"depth_mask/{v}"] = ("bits", np.packbits(m).tobytes(), m.shape)
            self._writer.write(pack_record(fields))
        self._actions.append(ep.action)
        self._proprio.append(ep.proprio)
        cams = {
            **{f"intrinsics_{v}": a for v, a in ep.intrinsics.items()},
            **{f"extrinsics_{v}": a for v, a in ep.extrinsics.items()},
        }
        if sorted(cams) != self._cam_keys:
            raise DataValidationError(
                f"{where(self.name, episode, split=self.split)}: camera arrays {sorted(cams)} "
                f"differ from the first episode's {self._cam_keys}"
            )
        for k, arr in cams.items():
            if k not in self._cams:
                self._cams[k] = _NpyAppender(os.path.join(self._work, f"{k}.npy"))
            self._cams[k].append(arr)
        self._hash.update(ep.action.astype(np.float32).tobytes())
        self._hash.update(ep.proprio.astype(np.float32).tobytes())
        self._frames += n
        return start

    def add_segment(self, start: int, length: int, language: str, *, episode: Any) -> None:
        """Registers an episode = ``length`` frames from row ``start`` (already written)."""
        if length <= 0:
            raise DataValidationError(
                f"{where(self.name, episode, split=self.split)}: empty episode (0 steps)"
            )
        if start < 0 or start + length > self._frames:
            raise DataValidationError(
                f"{where(self.name, episode, split=self.split)}: segment [{start}, "
                f"{start + length}) outside the {self._frames} written frames"
            )
        self._episodes.append((int(start), int(length)))
        self._language.append(language)
        self._hash.update(f"{start}:{length}:{language}\n".encode())

    def add_episode(self, ep: StandardEpisode, *, episode: Any) -> None:
        start = self.add_frames(ep, episode=episode)
        self.add_segment(start, len(ep), ep.language, episode=episode)

    def close(self, *, publish: bool = True) -> dict[str, Any]:
        """Finishes every file and writes ``meta.json``; returns the meta. With ``publish``
        (default) the store is then renamed into place; ``publish=False`` leaves it finished but
        hidden until :meth:`publish` (to publish several splits only once all are written).

        Any failure aborts: the partial directory is removed and a previous store is kept."""
        if self._state != "open":
            raise RuntimeError(f"StoreWriter for {self.dir!r} is already {self._state}")
        try:
            meta = self._finish()
            self._state = "finished"
            if publish:
                self.publish()
        except BaseException:
            self.abort()
            raise
        return meta

    def _finish(self) -> dict[str, Any]:
        self._writer.close()
        if not self._episodes:
            raise DataValidationError(
                f"{where(self.name, split=self.split)}: no episodes were written"
            )
        np.save(os.path.join(self._work, "episodes.npy"), np.asarray(self._episodes, np.int64))
        for appender in [self._actions, self._proprio, *self._cams.values()]:
            appender.close()
        with open(os.path.join(self._work, "language.json"), "w") as f:
            json.dump(self._language, f)
        meta = {
            "format_version": FORMAT_VERSION,
            "name": self.name,
            "split": self.split,
            "num_episodes": len(self._episodes),
            "num_frames": self._frames,
            "views": self._views,
            "depth_views": self._depth_views,
            "image_shapes": self._image_shapes,
            "image_formats": self._formats,
            "camera_arrays": self._cam_keys,
            "action_dim": 7,
            "proprio_dim": int(self._proprio_dim),
            "spec": self.spec,
            "content_hash": self._hash.hexdigest()[:16],
            "source": self.source,
        }
        with open(os.path.join(self._work, "meta.json"), "w") as f:
            json.dump(meta, f, indent=1)
        return meta

    def publish(self) -> None:
        """Renames the finished work directory to ``self.dir``; a store already there is moved
        aside first and deleted only once the new one is in place."""
        if self._state != "finished":
            raise RuntimeError(f"StoreWriter for {self.dir!r} is {self._state}, not finished")
        old = None
        if os.path.lexists(self.dir):
            old = os.path.join(
                os.path.dirname(self.dir), f".{self.split}.replaced-{uuid.uuid4().hex[:8]}"
            )
            os.rename(self.dir, old)
        try:
            os.rename(self._work, self.dir)
        except BaseException:
            if old is not None:
                os.rename(old, self.dir)
            raise
        self._state = "published"
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)

    def abort(self) -> None:
        """Drops everything written so far (idempotent; no-op once published); a previous
        store is left untouched."""
        if self._state in ("published", "aborted"):
            return
        if self._state == "open":
            for handle in [self._writer, self._actions, self._proprio, *self._cams.values()]:
                if handle is None:
                    continue
                try:
                    if handle is self._writer:
                        handle.close()
                    else:
                        handle.abort()
                except Exception:  # best effort: the directory is removed anyway
                    pass
        self._state = "aborted"
        shutil.rmtree(self._work, ignore_errors=True)
        with contextlib.suppress(OSError):  # the dataset directory, if nothing else is in it
            os.rmdir(os.path.dirname(self.dir))

    def __enter__(self) -> StoreWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()


# --------------------------------------------------------------------------- reader
class EpisodeStore:
    """Read side of one (dataset, split) directory. Picklable: handles open lazily per process.

    Construction validates every file the store will later read against ``meta.json``:
    ``episodes.npy`` and ``language.json`` (E entries, episode ranges inside the N frames),
    each ``.npy`` array (present, a valid header of N rows of the expected trailing shape and
    float32, and exactly as many bytes as that header declares) and ``frames.array_record``
    (present, a readable index of exactly N records). A missing, truncated or inconsistent file
    raises :class:`DataCorruptionError` naming the dataset, split and file, so a broken store is
    reported when the pipeline is built, not at the first batch.
    """

    def __init__(self, path: str | os.PathLike, *, dataset: str | None = None):
        self.path = os.fspath(path)
        self.name = dataset
        self.split = os.path.basename(os.path.normpath(self.path))
        meta_path = os.path.join(self.path, "meta.json")
        if not os.path.exists(meta_path):
            if PARTIAL_MARK in self.split:
                why = "an unfinished conversion (delete it)"
            elif os.path.isdir(self.path):
                why = "the directory exists but has no meta.json: an interrupted conversion"
            else:
                why = "missing meta.json"
            raise DataValidationError(
                f"{where(dataset)}: no converted store at {self.path!r} ({why}); "
                f"convert it first with `python -m falcon_jax.data.ingest`"
            )
        self.meta = self._load_json("meta.json", dict)
        if self.meta.get("format_version") != FORMAT_VERSION:
            raise DataValidationError(
                f"{where(dataset)}: store {self.path!r} has format_version "
                f"{self.meta.get('format_version')}, expected {FORMAT_VERSION}; re-convert it"
            )
        missing = [k for k in META_KEYS if k not in self.meta]
        if missing:
            raise DataCorruptionError(
                f"{self._at(file=meta_path)}: lacks the keys {missing}; re-convert the store"
            )
        self.name, self.split = self.meta["name"], self.meta["split"]
        self.episodes = self._load_episodes()
        self.language: list[str] = self._load_language()
        for key, trailing in self.array_layout().items():
            self._check_npy(key, trailing)
        self._check_frames()
        self._arrays: dict[str, np.ndarray] = {}
        self._frames = None

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_arrays"], state["_frames"] = {}, None
        return state

    # ------------------------------------------------------------------ validation
    def _at(self, key: str | None = None, file: str | None = None) -> str:
        return where(self.name, key=key, split=self.split, file=file)

    def _file(self, name: str) -> str:
        path = os.path.join(self.path, name)
        if not os.path.exists(path):
            raise DataCorruptionError(
                f"{self._at(file=path)}: missing from the store (meta.json lists "
                f"{self.meta.get('num_episodes')} episodes, {self.meta.get('num_frames')} "
                f"frames); re-convert the store"
            )
        return path

    def _load_json(self, name: str, kind: type):
        path = self._file(name) if name != "meta.json" else os.path.join(self.path, name)
        try:
            with open(path) as f:
                value = json.load(f)
        except (ValueError, UnicodeDecodeError) as e:
            raise DataCorruptionError(
                f"{self._at(file=path)}: not valid JSON ({os.path.getsize(path)} bytes; "
                f"truncated or corrupt): {e}; re-convert the store"
            ) from e
        if not isinstance(value, kind):
            raise DataCorruptionError(
                f"{self._at(file=path)}: expected a JSON {kind.__name__}, found "
                f"{type(value).__name__}; re-convert the store"
            )
        return value

    def _load_episodes(self) -> np.ndarray:
        path = self._file("episodes.npy")
        try:
            episodes = np.load(path)
        except (ValueError, OSError, EOFError) as e:
            raise DataCorruptionError(
                f"{self._at(file=path)}: not a readable .npy file "
                f"({os.path.getsize(path)} bytes; truncated or corrupt): {e}; re-convert the "
                f"store"
            ) from e
        n_eps, n_frames = self.num_episodes, self.num_frames
        if episodes.shape != (n_eps, 2) or episodes.dtype.kind not in "iu":
            raise DataCorruptionError(
                f"{self._at(file=path)}: expected ({n_eps}, 2) integer (start, length) rows "
                f"for the {n_eps} episodes of meta.json, found {episodes.shape} {episodes.dtype}"
            )
        start, length = episodes[:, 0], episodes[:, 1]
        outside = np.flatnonzero((start < 0) | (length < 0) | (start + length > n_frames))
        if outside.size:
            e = int(outside[0])
            raise DataCorruptionError(
                f"{where(self.name, e, split=self.split, file=path)}: frames "
                f"[{int(start[e])}, {int(start[e] + length[e])}) outside the {n_frames} frames "
                f"of meta.json"
            )
        return episodes

    def _load_language(self) -> list[str]:
        language = self._load_json("language.json", list)
        if len(language) != self.num_episodes or not all(isinstance(t, str) for t in language):
            raise DataCorruptionError(
                f"{self._at(file=os.path.join(self.path, 'language.json'))}: expected "
                f"{self.num_episodes} instruction strings (meta.json num_episodes), found "
                f"{len(language)} entries"
            )
        return language

    def array_layout(self) -> dict[str, tuple[int, ...]]:
        """``{array key: trailing shape}`` of every per-frame ``.npy`` array of the store."""
        layout = {
            "action": (int(self.meta["action_dim"]),),
            "proprio": (int(self.meta["proprio_dim"]),),
        }
        for key in self.meta["camera_arrays"]:
            layout[key] = (3, 3) if key.startswith("intrinsics_") else (3, 4)
        return layout

    def _check_npy(self, key: str, trailing: tuple[int, ...]) -> None:
        """Header and byte size of ``<key>.npy`` against meta.json, without mapping it."""
        path = self._file(f"{key}.npy")
        size = os.path.getsize(path)
        try:
            with open(path, "rb") as f:
                version = np.lib.format.read_magic(f)
                if version == (1, 0):
                    shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
                else:
                    shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
                data_offset = f.tell()
        except (ValueError, OSError, EOFError) as e:
            raise DataCorruptionError(
                f"{self._at(key, path)}: not a readable .npy file ({size} bytes; truncated or "
                f"corrupt header): {e}; re-convert the store"
            ) from e
        expected_shape = (self.num_frames, *trailing)
        if tuple(shape) != expected_shape or dtype != np.float32 or fortran:
            raise DataCorruptionError(
                f"{self._at(key, path)}: header declares {tuple(shape)} {dtype}"
                f"{' (Fortran order)' if fortran else ''}, meta.json implies {expected_shape} "
                f"float32; re-convert the store"
            )
        need = data_offset + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        if size != need:
            state = "truncated" if size < need else "has trailing bytes"
            raise DataCorruptionError(
                f"{self._at(key, path)}: {size} bytes, but its header declares "
                f"{tuple(shape)} {dtype} = {need} bytes ({state}); re-convert the store"
            )

    def _check_frames(self) -> None:
        """``frames.array_record``: a readable index of exactly ``num_frames`` records."""
        from array_record.python.array_record_module import ArrayRecordReader

        path = self._file(FRAMES_FILE)
        reader = ArrayRecordReader(path, "readahead_buffer_size:0")
        ok, records = reader.ok(), reader.num_records()
        with contextlib.suppress(RuntimeError):  # closing a failed reader re-raises its error
            reader.close()
        if not ok:
            raise DataCorruptionError(
                f"{self._at(file=path)}: not a readable ArrayRecord file "
                f"({os.path.getsize(path)} bytes; truncated or corrupt: its index cannot be "
                f"read); re-convert the store"
            )
        if records != self.num_frames:
            raise DataCorruptionError(
                f"{self._at(file=path)}: {records} frame records, meta.json num_frames "
                f"{self.num_frames}; re-convert the store"
            )

    # ------------------------------------------------------------------ arrays
    def array(self, key: str) -> np.ndarray:
        """A memory-mapped per-frame array: ``action``, ``proprio``, ``intrinsics_<view>``…"""
        if key not in self._arrays:
            path = os.path.join(self.path, f"{key}.npy")
            if not os.path.exists(path):
                raise DataValidationError(
                    f"{where(self.name, key=key)}: store {self.path!r} has no array {key!r}"
                )
            try:
                self._arrays[key] = np.load(path, mmap_mode="r")
            except (ValueError, OSError, EOFError) as e:  # changed on disk since validation
                raise DataCorruptionError(
                    f"{self._at(key, path)}: cannot be memory-mapped: {e}"
                ) from e
        return self._arrays[key]

    @property
    def actions(self) -> np.ndarray:
        return self.array("action")

    @property
    def proprio(self) -> np.ndarray:
        return self.array("proprio")

    @property
    def num_episodes(self) -> int:
        return int(self.meta["num_episodes"])

    @property
    def num_frames(self) -> int:
        return int(self.meta["num_frames"])

    # ------------------------------------------------------------------ frames
    def _frame_source(self):
        if self._frames is None:
            import grain

            self._frames = grain.sources.ArrayRecordDataSource(
                [os.path.join(self.path, FRAMES_FILE)]
            )
        return self._frames

    def read_frames(self, rows: Sequence[int]) -> list[dict[str, tuple[str, memoryview, Any]]]:
        """Raw (still encoded) records of the given frame rows."""
        rows = [int(r) for r in rows]
        try:
            blobs = self._frame_source().__getitems__(rows)
        except RuntimeError as e:  # riegeli / open errors (the file changed since validation)
            raise DataCorruptionError(
                f"{self._at(file=os.path.join(self.path, FRAMES_FILE))}: reading frame rows "
                f"{rows[:8]}{'…' if len(rows) > 8 else ''} failed: {e}"
            ) from e
        return [unpack_record(b) for b in blobs]


def decode_field(fmt: str, payload: Any, shape: Sequence[int] | None) -> np.ndarray:
    """Decodes one packed field (image, depth or depth mask)."""
    if fmt == "zf32":
        return np.frombuffer(zlib.decompress(bytes(payload)), np.float32).reshape(shape)
    if fmt == "bits":
        n = int(np.prod(shape))
        return np.unpackbits(np.frombuffer(payload, np.uint8))[:n].reshape(shape).astype(bool)
    return decode_image(fmt, payload, shape)


def store_path(root: str | os.PathLike, name: str, split: str) -> str:
    return os.path.join(os.fspath(root), name, split)


def available_splits(root: str | os.PathLike, name: str) -> list[str]:
    d = os.path.join(os.fspath(root), name)
    if not os.path.isdir(d):
        return []
    # hidden siblings are conversions in progress (``.<split>.partial-*``) or being replaced
    return sorted(
        s
        for s in os.listdir(d)
        if not s.startswith(".") and os.path.exists(os.path.join(d, s, "meta.json"))
    )

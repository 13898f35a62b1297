"""Corrupt inputs get DataCorruptionError naming the dataset and the file: a truncated TFRecord
shard during conversion (and no store is published), and a truncated, missing or inconsistent
file of a converted store, reported when the pipeline is built, not at the first batch."""

from __future__ import annotations

import json
import os
import shutil
import struct

import numpy as np
import pytest
from test_data_helpers import WordTokenizer, build_tfds, make_raw_episode, toy_episode

from falcon_jax.data import DataConfig, DataValidationError, ingest, make_dataset
from falcon_jax.data.errors import DataCorruptionError
from falcon_jax.data.store import EpisodeStore, available_splits

NAME = "toy_sim"  # a TFDS dataset in the falcon_sim schema (48×64 frames: small records)
INSTR = ["pick up the red cube", "push the block left", "open the drawer", "stack the cubes"]
STEPS = 3  # per episode: 4 episodes → 12 frames
FRAMES = STEPS * len(INSTR)


@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    """``tfds/``: the RLDS dataset (one shard); ``store/``: its conversion."""
    root = tmp_path_factory.mktemp("corrupt")
    rng = np.random.default_rng(0)
    eps = [make_raw_episode("falcon_sim", rng, STEPS, text)[0] for text in INSTR]
    build_tfds(root / "tfds", "falcon_sim", eps, name=NAME)
    ingest.convert_rlds(
        str(root / "tfds"), NAME, str(root / "store"), spec="falcon_sim", progress=False
    )
    return root


def _tfrecord_offsets(path) -> list[int]:
    """Byte offset of every record of a TFRecord file (framing: u64 length, u32 length CRC,
    payload, u32 payload CRC)."""
    offsets, pos, size = [], 0, os.path.getsize(path)
    with open(path, "rb") as f:
        while pos < size:
            offsets.append(pos)
            f.seek(pos)
            (length,) = struct.unpack("<Q", f.read(8))
            pos += 8 + 4 + length + 4
    assert pos == size
    return offsets


def _snapshot(directory) -> dict[str, bytes]:
    return {
        os.path.relpath(os.path.join(d, f), directory): open(os.path.join(d, f), "rb").read()
        for d, _, files in os.walk(directory)
        for f in files
    }


def _copy_store(sources, tmp_path):
    root = tmp_path / "store"
    shutil.copytree(sources / "store", root)
    return root, root / NAME / "train"


def _config(root) -> DataConfig:
    return DataConfig.tiny(data_dir=str(root), datasets=[NAME], val_fraction=0.0)


def test_truncated_tfrecord_shard_names_file_and_offset_and_publishes_nothing(
    sources, tmp_path, capsys
):
    tfds_dir = tmp_path / "tfds"
    shutil.copytree(sources / "tfds", tfds_dir)
    (shard,) = [
        os.path.join(d, f) for d, _, fs in os.walk(tfds_dir) for f in fs if ".tfrecord-" in f
    ]
    offsets = _tfrecord_offsets(shard)
    assert len(offsets) == len(INSTR)
    with open(shard, "r+b") as f:  # cut record 2 in the middle of its payload
        f.truncate(offsets[2] + 100)

    # a good store of the dataset is already there: the failed conversion must keep it as is
    out = tmp_path / "out"
    shutil.copytree(sources / "store" / NAME, out / NAME)
    before = _snapshot(out)
    with pytest.raises(DataCorruptionError) as exc:
        ingest.convert_rlds(str(tfds_dir), NAME, str(out), spec="falcon_sim", progress=False)
    msg = str(exc.value)
    assert msg.startswith(f"dataset '{NAME}' split 'train' episode 2 file '{shard}': "), msg
    assert f"record 2 of the shard, byte offset {offsets[2]}" in msg
    assert f"DataLossError: truncated record at {offsets[2]}" in msg
    assert _snapshot(out) == before  # no partial directory left, the old store untouched
    assert sorted(os.listdir(out / NAME)) == ["train"]

    # through the command line, into an empty root: exit status 2, the error, no store at all
    fresh = tmp_path / "fresh"
    rc = ingest.main(
        ["rlds", "--data_dir", str(tfds_dir), "--name", NAME, "--spec", "falcon_sim"]
        + ["--out", str(fresh), "--no_progress"]
    )
    assert rc == 2
    err = capsys.readouterr().err
    assert f"error: dataset '{NAME}' split 'train' episode 2 file '{shard}'" in err
    assert f"byte offset {offsets[2]}" in err
    assert available_splits(fresh, NAME) == []
    assert not (fresh / NAME).exists()


def _truncate(path, nbytes: int) -> None:
    with open(path, "r+b") as f:
        f.truncate(os.path.getsize(path) - nbytes)


NPY_HEADER = 128  # npy 1.0: magic + length + header dict padded to a multiple of 64


@pytest.mark.parametrize(
    "key, trailing",
    [("action", (7,)), ("proprio", (8,)), ("intrinsics_primary", (3, 3))],
)
def test_truncated_array_file_reported_at_build(sources, tmp_path, key, trailing):
    root, store = _copy_store(sources, tmp_path)
    path = store / f"{key}.npy"
    need = NPY_HEADER + FRAMES * int(np.prod(trailing)) * 4
    assert os.path.getsize(path) == need  # the intact file: header + 12 float32 rows
    _truncate(path, 10)
    shape = (FRAMES, *trailing)
    with pytest.raises(DataCorruptionError) as exc:
        make_dataset(_config(root), WordTokenizer(), seed=0)  # building, before any batch
    assert str(exc.value) == (
        f"dataset '{NAME}' split 'train' key '{key}' file '{path}': {need - 10} bytes, but its "
        f"header declares {shape} float32 = {need} bytes (truncated); re-convert the store"
    )


@pytest.mark.parametrize(
    "file, damage, found",
    [
        ("frames.array_record", "delete", "missing from the store"),
        ("frames.array_record", "halve", "not a readable ArrayRecord file"),
        ("episodes.npy", "halve", "not a readable .npy file"),
        ("language.json", "halve", "not valid JSON"),
        ("extrinsics_primary.npy", "delete", "missing from the store"),
    ],
)
def test_missing_or_truncated_store_file_reported_at_build(sources, tmp_path, file, damage, found):
    root, store = _copy_store(sources, tmp_path)
    path = store / file
    if damage == "delete":
        os.remove(path)
    else:
        _truncate(path, os.path.getsize(path) // 2)
    with pytest.raises(DataCorruptionError) as exc:
        make_dataset(_config(root), WordTokenizer(), seed=0)
    msg = str(exc.value)
    assert msg.startswith(f"dataset '{NAME}' split 'train' file '{path}': {found}"), msg


def test_frame_count_differs_from_meta(sources, tmp_path):
    """A frame file of another conversion (fewer records) is caught by its record count."""
    root, store = _copy_store(sources, tmp_path)
    meta = json.loads((store / "meta.json").read_text())
    assert meta["num_frames"] == FRAMES
    from array_record.python.array_record_module import ArrayRecordWriter

    writer = ArrayRecordWriter(str(store / "frames.array_record"), "group_size:1")
    for _ in range(FRAMES - 1):
        writer.write(b"x")
    writer.close()
    with pytest.raises(
        DataCorruptionError,
        match=rf"file '{store}/frames.array_record': {FRAMES - 1} frame records, meta.json "
        rf"num_frames {FRAMES}",
    ):
        EpisodeStore(store, dataset=NAME)


def test_intact_copy_builds_and_a_file_damaged_later_is_named_when_read(sources, tmp_path):
    root, store = _copy_store(sources, tmp_path)
    it, info = make_dataset(_config(root), WordTokenizer(), seed=0)
    assert info.report[0]["frames"] == FRAMES
    st = EpisodeStore(store, dataset=NAME)
    assert len(st.read_frames([0, 5])) == 2
    fresh = EpisodeStore(store, dataset=NAME)  # validated, frame reader not opened yet
    _truncate(store / "frames.array_record", os.path.getsize(store / "frames.array_record") // 2)
    with pytest.raises(
        DataCorruptionError,
        match=rf"dataset '{NAME}' split 'train' file '{store}/frames.array_record': reading "
        r"frame rows \[0, 5\] failed",
    ):
        fresh.read_frames([0, 5])


def test_failed_write_keeps_the_previous_store(tmp_path):
    rng = np.random.default_rng(0)
    ingest.write_episodes([toy_episode(rng, 3, "good")], str(tmp_path), "toy", "train")
    before = _snapshot(tmp_path)
    bad = [toy_episode(rng, 3, "a"), toy_episode(rng, 3, "b", views=("primary", "wrist"))]
    with pytest.raises(DataValidationError, match="camera views"):
        ingest.write_episodes(bad, str(tmp_path), "toy", "train")
    assert _snapshot(tmp_path) == before
    assert os.listdir(tmp_path / "toy") == ["train"]


def test_unfinished_store_directory_rejected(sources, tmp_path):
    """A directory without meta.json (an interrupted in-place conversion, or a hidden
    ``.<split>.partial-*`` sibling) is not a split and is rejected with the reason."""
    root, store = _copy_store(sources, tmp_path)
    partial = store.parent / ".train.partial-abc"
    shutil.copytree(store, partial)
    assert available_splits(root, NAME) == ["train"]  # hidden siblings are never listed
    os.remove(partial / "meta.json")
    with pytest.raises(DataValidationError, match=r"an unfinished conversion \(delete it\)"):
        EpisodeStore(partial, dataset=NAME)
    os.remove(store / "meta.json")
    with pytest.raises(DataValidationError, match=r"has no meta.json: an interrupted conversion"):
        EpisodeStore(store, dataset=NAME)
    assert available_splits(root, NAME) == []


def test_failing_record_located_in_the_next_shard(tmp_path):
    """Shards are read in order: after the last record of shard 0 the failure is in shard 1,
    whose re-read gives the record index and the byte offset."""
    from types import SimpleNamespace

    from falcon_jax.data import rlds_reader

    tf = rlds_reader._tf()
    paths = [str(tmp_path / f"x-train.tfrecord-0000{k}-of-00002") for k in range(2)]
    for path in paths:
        with tf.io.TFRecordWriter(path) as w:
            for r in range(3):
                w.write(bytes([r]) * 50)
    offsets = _tfrecord_offsets(paths[1])
    with open(paths[1], "r+b") as f:
        f.truncate(offsets[1] + 30)  # shard 1: record 0 reads, record 1 is cut
    files = [SimpleNamespace(filename=p, skip=0, take=3) for p in paths]
    builder = SimpleNamespace(
        info=SimpleNamespace(
            splits={"train": SimpleNamespace(file_instructions=files)}, file_format="tfrecord"
        )
    )
    err = tf.errors.DataLossError(None, None, f"truncated record at {offsets[1]}")
    got = rlds_reader._corrupt_shard_error(
        builder, "train", "x", 4, "x-train.tfrecord-00000-of-00002__2", err
    )
    assert isinstance(got, DataCorruptionError)
    assert str(got).startswith(
        f"dataset 'x' split 'train' episode 4 file '{paths[1]}': the shard "
        f"({offsets[1] + 30} bytes) is truncated or corrupt at record 1 of the shard, byte "
        f"offset {offsets[1]} — DataLossError: truncated record at {offsets[1]}"
    ), str(got)

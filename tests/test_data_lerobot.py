"""LeRobot v2.1 / v3.0 → store conversion (falcon_jax.data.lerobot) on datasets written here with
pyarrow + PyAV, and a declared custom RLDS dataset in the same mapping vocabulary.

Frames are flat grey whose level encodes (episode, frame, camera), so decoded frames are checked
against the level written within codec tolerance; actions, state and tasks are known arrays."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from falcon_jax.data import lerobot
from falcon_jax.data.errors import DataCorruptionError, DataValidationError
from falcon_jax.data.store import EpisodeStore, available_splits, decode_field

FPS = 10
HW = (32, 32)
LENGTHS = (5, 4, 6)
TASKS = ["pick up the red block", "open the drawer"]
CAMS = ("observation.images.top", "observation.images.wrist")
CODEC_TOL = 2  # grey levels (x264 crf 0, yuv420p); see level()
V21_DATA = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_VIDEO = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
V30_DATA = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V30_VIDEO = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
V30_FILE_OF_EPISODE = (0, 0, 1)  # episodes 0, 1 share data/video file 0; episode 2 is file 1
MAPPING = {
    "images": {"primary": "observation.images.top", "wrist": "observation.images.wrist"},
    "arm": ["action[:6]"],
    "gripper": "action[6]",
    "proprio": ["observation.state"],
}


def level(episode: int, t: int, cam: str) -> int:
    """Grey level of frame t of an episode: unique over the dataset (12 apart), wrist +6."""
    frame = sum(LENGTHS[:episode]) + t
    return 16 + 12 * frame + (6 if cam.endswith("wrist") else 0)


def episode_values(e: int, n: int) -> dict[str, np.ndarray]:
    t = np.arange(n, dtype=np.float32)
    action = np.stack([e + 0.1 * t + 0.01 * d for d in range(6)] + [t % 2], 1)
    state = np.stack([10 * e + t + 0.5 * d for d in range(8)], 1)
    return dict(
        action=action.astype(np.float32),
        state=state.astype(np.float32),
        timestamp=(t / FPS).astype(np.float32),
        task_index=np.full(n, e % 2, np.int64),
    )


def write_video(path, levels, *, hw=HW):
    import av

    os.makedirs(os.path.dirname(path), exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=FPS)
        stream.height, stream.width = hw
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": "0", "g": "3"}  # keyframes every 3 frames: seeking is exercised
        for i, v in enumerate(levels):
            frame = av.VideoFrame.from_ndarray(np.full((*hw, 3), v, np.uint8), format="rgb24")
            frame.pts = i
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def write_parquet(path, rows: dict, *, fixed: bool, drop=()):
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = {}
    for key, arr in rows.items():
        if key in drop:
            continue
        if arr.ndim == 2:
            typ = pa.list_(pa.float32(), arr.shape[1]) if fixed else pa.list_(pa.float32())
            cols[key] = pa.array(arr.tolist(), type=typ)
        else:
            cols[key] = pa.array(arr)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    pq.write_table(pa.table(cols), str(path))


def features(action_dim=7):
    video = {"dtype": "video", "shape": [*HW, 3], "names": ["height", "width", "channels"]}
    scalar = {"dtype": "int64", "shape": [1], "names": None}
    return {
        **{c: dict(video, info={"video.fps": FPS, "video.codec": "h264"}) for c in CAMS},
        "observation.state": {"dtype": "float32", "shape": [8], "names": None},
        "action": {"dtype": "float32", "shape": [action_dim], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": scalar,
        "episode_index": scalar,
        "index": scalar,
        "task_index": scalar,
    }


def rows_of(e, n, first_index, values):
    return {
        "observation.state": values["state"],
        "action": values["action"],
        "timestamp": values["timestamp"],
        "frame_index": np.arange(n, dtype=np.int64),
        "episode_index": np.full(n, e, np.int64),
        "index": first_index + np.arange(n, dtype=np.int64),
        "task_index": values["task_index"],
    }


def write_info(root: str, version: str, lengths) -> None:
    """``meta/info.json`` of a test dataset: the keys v2.1 and v3.0 share, then the version's own
    (docs/data.md, "LeRobot on-disk layouts")."""
    if version == "v2.1":
        paths = {"data_path": V21_DATA, "video_path": V21_VIDEO}
        own = {"total_videos": len(lengths) * len(CAMS), "total_chunks": 1}
    else:
        paths = {"data_path": V30_DATA, "video_path": V30_VIDEO}
        own = {"data_files_size_in_mb": 100, "video_files_size_in_mb": 200}
    info = {
        "codebase_version": version,
        "robot_type": "test_arm",
        "total_episodes": len(lengths),
        "total_frames": sum(lengths),
        "total_tasks": len(TASKS),
        "chunks_size": 1000,
        "fps": FPS,
        "splits": {"train": f"0:{len(lengths)}"},
        **paths,
        "features": features(),
        **own,
    }
    os.makedirs(os.path.join(root, "meta"), exist_ok=True)
    with open(os.path.join(root, "meta", "info.json"), "w") as f:
        json.dump(info, f)


def write_v21(root, lengths=LENGTHS):
    """A LeRobot v2.1 dataset: one Parquet and one MP4 per camera per episode."""
    root = str(root)
    values = [episode_values(e, n) for e, n in enumerate(lengths)]
    write_info(root, "v2.1", lengths)
    with open(os.path.join(root, "meta", "tasks.jsonl"), "w") as f:
        f.writelines(json.dumps({"task_index": i, "task": t}) + "\n" for i, t in enumerate(TASKS))
    with open(os.path.join(root, "meta", "episodes.jsonl"), "w") as f:
        for e, n in enumerate(lengths):
            f.write(json.dumps({"episode_index": e, "tasks": [TASKS[e % 2]], "length": n}) + "\n")
    first = 0
    for e, n in enumerate(lengths):
        fields = dict(episode_chunk=0, episode_index=e)
        write_parquet(
            os.path.join(root, V21_DATA.format(**fields)),
            rows_of(e, n, first, values[e]),
            fixed=False,
        )
        for cam in CAMS:
            write_video(
                os.path.join(root, V21_VIDEO.format(video_key=cam, **fields)),
                [level(e, t, cam) for t in range(n)],
            )
        first += n
    return values


def write_v30(root, lengths=LENGTHS):
    """A LeRobot v3.0 dataset: episodes concatenated into shared Parquet / MP4 files."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = str(root)
    values = [episode_values(e, n) for e, n in enumerate(lengths)]
    write_info(root, "v3.0", lengths)
    os.makedirs(os.path.join(root, "meta", "episodes", "chunk-000"))
    pq.write_table(
        pa.table({"task_index": pa.array(range(len(TASKS)), pa.int64()), "task": TASKS}),
        os.path.join(root, "meta", "tasks.parquet"),
    )
    meta = {
        k: []
        for k in (
            "episode_index",
            "tasks",
            "length",
            "dataset_from_index",
            "dataset_to_index",
            "data/chunk_index",
            "data/file_index",
        )
    }
    for cam in CAMS:
        for k in ("chunk_index", "file_index", "from_timestamp", "to_timestamp"):
            meta[f"videos/{cam}/{k}"] = []
    first, per_file = 0, {}
    for e, n in enumerate(lengths):
        file = V30_FILE_OF_EPISODE[e]
        group = per_file.setdefault(file, [])
        start_s = sum(lengths[i] for i in group) / FPS
        group.append(e)
        meta["episode_index"].append(e)
        meta["tasks"].append([TASKS[e % 2]])
        meta["length"].append(n)
        meta["dataset_from_index"].append(first)
        meta["dataset_to_index"].append(first + n)
        meta["data/chunk_index"].append(0)
        meta["data/file_index"].append(file)
        for cam in CAMS:
            meta[f"videos/{cam}/chunk_index"].append(0)
            meta[f"videos/{cam}/file_index"].append(file)
            meta[f"videos/{cam}/from_timestamp"].append(start_s)
            meta[f"videos/{cam}/to_timestamp"].append(start_s + n / FPS)
        first += n
    pq.write_table(
        pa.table(meta), os.path.join(root, "meta", "episodes", "chunk-000", "file-000.parquet")
    )
    first = 0
    starts = np.concatenate([[0], np.cumsum(lengths)])
    for file, group in per_file.items():
        rows = [rows_of(e, lengths[e], starts[e], values[e]) for e in group]
        merged = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
        write_parquet(
            os.path.join(root, V30_DATA.format(chunk_index=0, file_index=file)), merged, fixed=True
        )
        for cam in CAMS:
            write_video(
                os.path.join(root, V30_VIDEO.format(video_key=cam, chunk_index=0, file_index=file)),
                [level(e, t, cam) for e in group for t in range(lengths[e])],
            )
    return values


def episode_of(store: EpisodeStore, e: int):
    s, n = (int(x) for x in store.episodes[e])
    frames = store.read_frames(range(s, s + n))
    views = {
        v: np.stack([decode_field(*rec[f"image/{v}"]) for rec in frames])
        for v in store.meta["views"]
    }
    return np.asarray(store.actions[s : s + n]), np.asarray(store.proprio[s : s + n]), views


def check_frames(views: dict, e: int, n: int):
    for view, cam in (("primary", CAMS[0]), ("wrist", CAMS[1])):
        got = views[view].astype(int)
        assert got.shape == (n, *HW, 3)
        want = np.array([level(e, t, cam) for t in range(n)])[:, None, None, None]
        assert np.abs(got - want).max() <= CODEC_TOL, (view, e)


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def v21(tmp_path_factory):
    root = tmp_path_factory.mktemp("v21") / "ds"
    return root, write_v21(root)


@pytest.fixture(scope="module")
def v30(tmp_path_factory):
    root = tmp_path_factory.mktemp("v30") / "ds"
    return root, write_v30(root)


# --------------------------------------------------------------------------- conversion
def test_v21_converts_with_the_default_mapping_through_the_cli(v21, tmp_path):
    from falcon_jax.data.ingest import main

    root, values = v21
    out = tmp_path / "store"
    rc = main(
        ["lerobot", "--root", str(root), "--name", "arm21", "--out", str(out), "--no_progress"]
    )
    assert rc == 0
    store = EpisodeStore(out / "arm21" / "train")
    assert store.num_episodes == len(LENGTHS) and store.num_frames == sum(LENGTHS)
    assert store.meta["views"] == ["primary", "wrist"]
    assert store.meta["image_formats"] == {"primary": "png", "wrist": "png"}
    assert store.meta["image_shapes"]["primary"] == [*HW, 3]
    assert store.meta["spec"]["source_format"] == "lerobot v2.1"
    for e, n in enumerate(LENGTHS):
        action, proprio, views = episode_of(store, e)
        np.testing.assert_array_equal(action, values[e]["action"])
        np.testing.assert_array_equal(proprio, values[e]["state"])
        assert store.language[e] == TASKS[e % 2]
        check_frames(views, e, n)
    assert not os.path.exists(out / "arm21" / f".train{lerobot.RESUME_SUFFIX}")


def test_v30_with_mapping_file_and_absolute_action_differencing(v30, tmp_path):
    """Episodes share Parquet / MP4 files (episode 1 starts 0.5 s into file 0); the mapping
    declares the actions absolute: arm = forward differences of action[:6], last step dropped."""
    root, values = v30
    mapping = dict(MAPPING, relabel_arm_from_state="action[:6]", gripper_rule="invert")
    (tmp_path / "m.json").write_text(json.dumps(mapping))
    metas = lerobot.convert_lerobot(
        root, "arm30", tmp_path / "store", mapping=str(tmp_path / "m.json"), progress=False
    )
    store = EpisodeStore(tmp_path / "store" / "arm30" / "train")
    assert metas["train"]["resumed_episodes"] == 0
    assert store.meta["spec"]["source_format"] == "lerobot v3.0"
    assert store.num_frames == sum(LENGTHS) - len(LENGTHS)
    for e, n in enumerate(LENGTHS):
        action, proprio, views = episode_of(store, e)
        a = values[e]["action"]
        np.testing.assert_allclose(action[:, :6], a[1:, :6] - a[:-1, :6], rtol=0, atol=1e-6)
        np.testing.assert_array_equal(action[:, 6], 1.0 - a[:-1, 6])
        np.testing.assert_array_equal(proprio, values[e]["state"][:-1])
        assert store.language[e] == TASKS[e % 2]
        check_frames(views, e, n - 1)


def test_v30_and_v21_of_the_same_data_give_the_same_store(v21, v30, tmp_path):
    m21 = lerobot.convert_lerobot(v21[0], "same", tmp_path / "a", mapping=MAPPING, progress=False)
    m30 = lerobot.convert_lerobot(v30[0], "same", tmp_path / "b", mapping=MAPPING, progress=False)
    assert m21["train"]["content_hash"] == m30["train"]["content_hash"]  # actions, proprio, text
    a, b = (EpisodeStore(p / "same" / "train") for p in (tmp_path / "a", tmp_path / "b"))
    for e in range(len(LENGTHS)):
        va, vb = episode_of(a, e)[2], episode_of(b, e)[2]
        for view in va:
            assert np.abs(va[view].astype(int) - vb[view].astype(int)).max() <= CODEC_TOL


def test_converted_store_trains_unchanged(v30, tmp_path):
    """make_dataset (windows, statistics, batches) reads the LeRobot store like any other."""
    from test_data_helpers import WordTokenizer

    from falcon_jax.data import DataConfig, make_dataset

    lerobot.convert_lerobot(v30[0], "arm30", tmp_path / "store", mapping=MAPPING, progress=False)
    cfg = DataConfig.tiny(
        data_dir=str(tmp_path / "store"),
        datasets=("arm30",),
        views=("primary", "wrist"),
        val_fraction=0.0,
        verbose=False,
    )
    it, info = make_dataset(cfg, WordTokenizer(), seed=0)
    batch = next(it)
    assert batch["image_primary"].shape[:2] == (cfg.batch_size, cfg.window)
    assert batch["action"].shape == (cfg.batch_size, cfg.window, cfg.chunk, 7)
    all_actions = np.concatenate([v["action"] for v in v30[1]])
    stats = info.statistics["arm30"]["action"]
    np.testing.assert_allclose(stats["max"], all_actions.max(0), rtol=1e-6)


def test_splits_of_info_json_and_embedded_image_features(v21, tmp_path):
    """splits {"train": "0:2", "val": "2:3"} → two stores; the wrist camera as an ``image``
    feature (PNG bytes embedded in the Parquet rows, LeRobot's struct {bytes, path})."""
    import io

    import pyarrow as pa
    import pyarrow.parquet as pq
    from PIL import Image

    root = tmp_path / "ds"
    shutil.copytree(v21[0], root)
    info = json.loads((root / "meta" / "info.json").read_text())
    info["splits"] = {"train": "0:2", "val": "2:3"}
    info["features"][CAMS[1]]["dtype"] = "image"
    (root / "meta" / "info.json").write_text(json.dumps(info))
    shutil.rmtree(root / "videos" / "chunk-000" / CAMS[1])
    for e, n in enumerate(LENGTHS):
        data = _path(root, V21_DATA).replace("episode_000001", f"episode_{e:06d}")
        table = pq.read_table(data)
        cells = []
        for t in range(n):
            buf = io.BytesIO()
            Image.fromarray(np.full((*HW, 3), level(e, t, CAMS[1]), np.uint8)).save(buf, "PNG")
            cells.append({"bytes": buf.getvalue(), "path": None})
        typ = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
        pq.write_table(table.append_column(CAMS[1], pa.array(cells, typ)), data)
    metas = _convert(root, tmp_path / "out")
    assert sorted(metas) == ["train", "val"]
    assert available_splits(tmp_path / "out", "ds") == ["train", "val"]
    train, val = (EpisodeStore(tmp_path / "out" / "ds" / s) for s in ("train", "val"))
    assert train.num_episodes == 2 and val.num_episodes == 1
    action, _, views = episode_of(val, 0)
    np.testing.assert_array_equal(action, v21[1][2]["action"])
    check_frames(views, 2, LENGTHS[2])
    want = np.array([level(2, t, CAMS[1]) for t in range(LENGTHS[2])])
    np.testing.assert_array_equal(views["wrist"][:, 0, 0, 0], want)  # PNG: exact


@pytest.mark.parametrize(("encoding", "size", "tol"), [("jpeg", (16, 16), 3), ("raw", None, 2)])
def test_image_encodings_and_resize(v30, tmp_path, encoding, size, tol):
    root, _ = v30
    meta = lerobot.convert_lerobot(
        root,
        "enc",
        tmp_path,
        mapping=MAPPING,
        image_encoding=encoding,
        image_size=size,
        progress=False,
    )["train"]
    hw = size or HW
    assert meta["image_formats"] == {"primary": encoding, "wrist": encoding}
    assert meta["image_shapes"]["wrist"] == [*hw, 3]
    store = EpisodeStore(tmp_path / "enc" / "train")
    for e, n in enumerate(LENGTHS):
        wrist = episode_of(store, e)[2]["wrist"].astype(int)
        want = np.array([level(e, t, CAMS[1]) for t in range(n)])[:, None, None, None]
        assert wrist.shape == (n, *hw, 3) and np.abs(wrist - want).max() <= tol


def test_default_mapping_needs_an_unambiguous_dataset(broken, tmp_path):
    root, _ = broken
    info = json.loads((root / "meta" / "info.json").read_text())
    layout = lerobot.open_layout(root, "ds")
    assert lerobot.default_mapping(layout) == {
        "images": {"primary": CAMS[0], "wrist": CAMS[1]},
        "arm": ["action[:6]"],
        "gripper": "action[6]",
        "proprio": ["observation.state"],
    }
    info["features"]["observation.images.side"] = info["features"][CAMS[0]]
    (root / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(DataValidationError, match="one third-person and at most one wrist"):
        _convert(root, tmp_path / "out", mapping=None)
    del info["features"]["observation.images.side"]
    info["features"]["action"]["shape"] = [14]
    (root / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(DataValidationError, match=r"'action' has shape \[14\]"):
        _convert(root, tmp_path / "out", mapping=None)


# --------------------------------------------------------------------------- resume
def _store_files(path):
    store = EpisodeStore(path)
    frames = [
        tuple((k, f, bytes(p)) for k, (f, p, _) in sorted(r.items()))
        for r in store.read_frames(range(store.num_frames))
    ]
    return (
        np.asarray(store.actions),
        np.asarray(store.proprio),
        store.episodes.tolist(),
        store.language,
        frames,
    )


def test_resume_after_a_kill_decodes_only_the_missing_episodes(v30, tmp_path, monkeypatch):
    root, kill_at = v30[0], 2
    clean = lerobot.convert_lerobot(
        root, "arm", tmp_path / "clean", mapping=MAPPING, progress=False
    )
    real_read = lerobot.read_episode
    real_decode = lerobot.decode_video_frames

    def killed(layout, ref, *a, **kw):
        if ref.index == kill_at:
            raise KeyboardInterrupt("injected kill")
        return real_read(layout, ref, *a, **kw)

    monkeypatch.setattr(lerobot, "read_episode", killed)
    with pytest.raises(KeyboardInterrupt):
        lerobot.convert_lerobot(root, "arm", tmp_path / "out", mapping=MAPPING, progress=False)
    assert available_splits(tmp_path / "out", "arm") == []  # nothing published
    cache = tmp_path / "out" / "arm" / f".train{lerobot.RESUME_SUFFIX}"
    assert sorted(p for p in os.listdir(cache) if p.endswith(".rec")) == [
        f"episode_{e:09d}.rec" for e in range(kill_at)
    ]

    read, decoded = [], []

    def recording_read(layout, ref, *a, **kw):
        read.append(ref.index)
        return real_read(layout, ref, *a, **kw)

    def recording_decode(path, times, **kw):
        decoded.append((os.path.basename(path), round(float(times[0]), 3)))
        return real_decode(path, times, **kw)

    monkeypatch.setattr(lerobot, "read_episode", recording_read)
    monkeypatch.setattr(lerobot, "decode_video_frames", recording_decode)
    metas = lerobot.convert_lerobot(root, "arm", tmp_path / "out", mapping=MAPPING, progress=False)
    assert read == list(range(kill_at, len(LENGTHS)))
    assert len(decoded) == len(CAMS) * (len(LENGTHS) - kill_at)
    assert metas["train"]["resumed_episodes"] == kill_at
    assert metas["train"]["content_hash"] == clean["train"]["content_hash"]
    want = _store_files(tmp_path / "clean" / "arm" / "train")
    got = _store_files(tmp_path / "out" / "arm" / "train")
    for w, g in zip(want, got):
        if isinstance(w, np.ndarray):
            np.testing.assert_array_equal(g, w)
        else:
            assert g == w
    assert not cache.exists()


def test_resume_cache_of_other_settings_is_discarded(v30, tmp_path, monkeypatch):
    root = v30[0]
    real_read = lerobot.read_episode

    def killed(layout, ref, *a, **kw):
        if ref.index == 1:
            raise KeyboardInterrupt("injected kill")
        return real_read(layout, ref, *a, **kw)

    monkeypatch.setattr(lerobot, "read_episode", killed)
    with pytest.raises(KeyboardInterrupt):
        lerobot.convert_lerobot(root, "arm", tmp_path, mapping=MAPPING, progress=False)
    monkeypatch.setattr(lerobot, "read_episode", real_read)
    metas = lerobot.convert_lerobot(
        root, "arm", tmp_path, mapping=dict(MAPPING, proprio=[]), progress=False
    )
    assert metas["train"]["resumed_episodes"] == 0
    assert EpisodeStore(tmp_path / "arm" / "train").meta["proprio_dim"] == 1


# --------------------------------------------------------------------------- bad inputs
@pytest.fixture
def broken(v21, tmp_path):
    """A fresh copy of the v2.1 dataset to damage."""
    root = tmp_path / "ds"
    shutil.copytree(v21[0], root)
    return root, v21[1]


def _convert(root, out, **kw):
    return lerobot.convert_lerobot(
        root, "ds", out, mapping=kw.pop("mapping", MAPPING), progress=False, **kw
    )


def _path(root, template, **fields):
    return str(root / template.format(episode_chunk=0, episode_index=1, **fields))


def test_missing_video_file(broken, tmp_path):
    root, _ = broken
    video = _path(root, V21_VIDEO, video_key=CAMS[1])
    os.remove(video)
    with pytest.raises(DataCorruptionError, match="video file missing") as e:
        _convert(root, tmp_path / "out")
    assert "episode 1" in str(e.value) and repr(video) in str(e.value)
    assert available_splits(tmp_path / "out", "ds") == []


def test_missing_parquet_file(broken, tmp_path):
    root, _ = broken
    data = _path(root, V21_DATA)
    os.remove(data)
    with pytest.raises(DataCorruptionError, match="Parquet file missing") as e:
        _convert(root, tmp_path / "out")
    assert "episode 1" in str(e.value) and repr(data) in str(e.value)


def test_missing_tasks_table(broken, tmp_path):
    root, _ = broken
    os.remove(root / "meta" / "tasks.jsonl")
    with pytest.raises(DataCorruptionError, match=r"tasks\.jsonl.*missing"):
        _convert(root, tmp_path / "out")


def test_video_shorter_than_its_parquet_rows(broken, tmp_path):
    root, _ = broken
    video = _path(root, V21_VIDEO, video_key=CAMS[0])
    write_video(video, [level(1, t, CAMS[0]) for t in range(LENGTHS[1] - 2)])
    with pytest.raises(DataValidationError, match="shorter than its Parquet rows") as e:
        _convert(root, tmp_path / "out")
    msg = str(e.value)
    assert "episode 1" in msg and repr(video) in msg and "row 2 of 4" in msg


def test_feature_absent_from_the_parquet(broken, tmp_path):
    root, values = broken
    data = _path(root, V21_DATA)
    write_parquet(
        data, rows_of(1, LENGTHS[1], 5, values[1]), fixed=False, drop=("observation.state",)
    )
    with pytest.raises(DataValidationError, match=r"columns \['observation.state'\] absent") as e:
        _convert(root, tmp_path / "out")
    assert "episode 1" in str(e.value) and repr(data) in str(e.value)


def test_mapping_names_an_unknown_feature(broken, tmp_path):
    root, _ = broken
    with pytest.raises(DataValidationError, match="no feature 'observation.joints'"):
        _convert(root, tmp_path / "out", mapping=dict(MAPPING, proprio=["observation.joints"]))
    with pytest.raises(DataValidationError, match="not a video/image feature"):
        _convert(root, tmp_path / "out", mapping=dict(MAPPING, images={"primary": "action"}))
    with pytest.raises(DataValidationError, match="give 5 values, expected 6"):
        _convert(root, tmp_path / "out", mapping=dict(MAPPING, arm=["action[:5]"]))


def test_feature_of_the_wrong_shape(broken, tmp_path):
    root, values = broken
    data = _path(root, V21_DATA)
    rows = rows_of(1, LENGTHS[1], 5, values[1])
    rows["action"] = rows["action"][:, :6]
    write_parquet(data, rows, fixed=False)
    with pytest.raises(
        DataValidationError, match=r"rows have shape \(6,\), info.json declares \(7,\)"
    ) as e:
        _convert(root, tmp_path / "out")
    assert "episode 1" in str(e.value) and "'action'" in str(e.value)


def test_video_frames_of_the_wrong_size(broken, tmp_path):
    root, _ = broken
    video = _path(root, V21_VIDEO, video_key=CAMS[1])
    write_video(video, [level(1, t, CAMS[1]) for t in range(LENGTHS[1])], hw=(32, 48))
    with pytest.raises(
        DataValidationError, match=r"frames are \(32, 48, 3\), info.json declares \(32, 32, 3\)"
    ) as e:
        _convert(root, tmp_path / "out")
    assert repr(video) in str(e.value)


def test_timestamp_gap(broken, tmp_path):
    root, values = broken
    data = _path(root, V21_DATA)
    rows = rows_of(1, LENGTHS[1], 5, values[1])
    rows["timestamp"] = rows["timestamp"].copy()
    rows["timestamp"][3:] += 1.0 / FPS  # a dropped frame between rows 2 and 3
    write_parquet(data, rows, fixed=False)
    with pytest.raises(DataValidationError, match="timestamp gap between rows 2 and 3") as e:
        _convert(root, tmp_path / "out")
    assert "episode 1" in str(e.value) and repr(data) in str(e.value)


def test_unsupported_codebase_version(broken, tmp_path):
    root, _ = broken
    info = json.loads((root / "meta" / "info.json").read_text())
    info["codebase_version"] = "v2.0"
    (root / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(DataValidationError, match="codebase_version 'v2.0'"):
        _convert(root, tmp_path / "out")


# --------------------------------------------------------------------------- custom RLDS
def test_declared_custom_rlds_dataset_in_the_same_vocabulary(tmp_path):
    """A user's own RLDS (not in the registry) declared as a DatasetSpec dict — absolute
    end-effector state differenced into arm deltas, gripper −1/+1 → [0, 1] — converted by the CLI
    from a JSON file, no code."""
    from test_data_helpers import build_tfds, make_raw_episode

    from falcon_jax.data.ingest import main
    from falcon_jax.data.registry import OXE_DATASETS, DatasetSpec

    declared = {
        "name": "my_arm",
        "images": {"primary": "image", "wrist": "wrist_image"},
        "arm": ["action[:6]"],
        "gripper": "action[6]",
        "gripper_rule": "pm1_to_01",
        "proprio": ["observation/state"],
        "language": "language_instruction",
        "relabel_arm_from_state": "observation/state[:6]",
    }
    assert "my_arm" not in OXE_DATASETS
    DatasetSpec.from_dict(declared)  # validates the vocabulary without reading data
    rng = np.random.default_rng(3)
    eps, raws = zip(
        *[
            make_raw_episode("falcon_sim", rng, n, t)
            for n, t in ((5, "stack the cups"), (4, "wipe"))
        ]
    )
    build_tfds(tmp_path / "raw", "falcon_sim", list(eps), name="my_arm")
    (tmp_path / "my_arm.json").write_text(json.dumps(declared))
    rc = main(
        ["rlds", "--data_dir", str(tmp_path / "raw"), "--name", "my_arm"]
        + ["--spec", str(tmp_path / "my_arm.json"), "--out", str(tmp_path / "store")]
        + ["--no_progress"]
    )
    assert rc == 0
    store = EpisodeStore(tmp_path / "store" / "my_arm" / "train")
    assert store.meta["views"] == ["primary", "wrist"] and store.meta["proprio_dim"] == 8
    rows = {t: i for i, t in enumerate(store.language)}
    for text, raw in zip(("stack the cups", "wipe"), raws):
        s, n = (int(x) for x in store.episodes[rows[text]])
        state, action = raw["state"], raw["action"]
        assert n == len(state) - 1
        got = np.asarray(store.actions[s : s + n])
        np.testing.assert_allclose(got[:, :6], state[1:, :6] - state[:-1, :6], rtol=0, atol=1e-6)
        np.testing.assert_array_equal(got[:, 6], (action[:-1, 6] + 1) / 2)
        np.testing.assert_array_equal(store.proprio[s : s + n], state[:-1])

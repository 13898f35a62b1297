"""Every construction-time validation error, with the dataset / episode / key it names."""

from __future__ import annotations

import numpy as np
import pytest
from test_data_helpers import WordTokenizer, build_tfds, make_raw_episode, toy_episode

from falcon_jax.data import DataConfig, DatasetSpec, DataValidationError, make_dataset
from falcon_jax.data.ingest import convert_rlds, write_episodes
from falcon_jax.data.registry import get_spec
from falcon_jax.data.transforms import standardize_episode


@pytest.fixture(scope="module")
def taco_tfds(tmp_path_factory):
    root = tmp_path_factory.mktemp("val_tfds")
    rng = np.random.default_rng(0)
    good = [make_raw_episode("taco_play", rng, 3, "open drawer")[0]]
    build_tfds(root, "taco_play", good)
    nan = [
        make_raw_episode("taco_play", rng, 3, "open drawer")[0],
        make_raw_episode("taco_play", rng, 4, "close drawer", nan_at=1)[0],
    ]
    build_tfds(root, "taco_play", nan, name="taco_nan")
    empty = [make_raw_episode("taco_play", rng, 2, "open drawer")[0], {"steps": []}]
    build_tfds(root, "taco_play", empty, name="taco_empty")
    return root


def _store(tmp_path, name="toy", language="pick it", n=4, **kw):
    rng = np.random.default_rng(0)
    write_episodes(
        [
            toy_episode(rng, n, "good one", hw=(14, 14)),
            toy_episode(rng, n, language, hw=(14, 14), **kw),
        ],
        str(tmp_path),
        name,
        "train",
    )
    return DataConfig.tiny(
        data_dir=str(tmp_path), datasets=[name], val_fraction=0.0, image_size=(14, 14)
    )


def test_missing_data_dir(tmp_path):
    cfg = DataConfig.tiny(data_dir=str(tmp_path / "nowhere"), datasets=["toy"])
    with pytest.raises(
        DataValidationError,
        match=r"config.data.data_dir '.*nowhere' does not "
        r"exist",
    ):
        make_dataset(cfg, WordTokenizer(), seed=0)
    with pytest.raises(
        DataValidationError,
        match=r"dataset 'taco_play': data dir '.*nowhere' "
        r"does not exist",
    ):
        convert_rlds(str(tmp_path / "nowhere"), "taco_play", str(tmp_path / "out"))


def test_unknown_dataset_name(tmp_path):
    _store(tmp_path)
    cfg = DataConfig.tiny(data_dir=str(tmp_path), datasets=["bridge_origg"])
    with pytest.raises(
        DataValidationError,
        match=r"dataset 'bridge_origg': unknown dataset — "
        r"not converted under data_dir .* \(has "
        r"\['toy'\]\) and not in the registry",
    ):
        make_dataset(cfg, WordTokenizer(), seed=0)
    cfg = DataConfig.tiny(data_dir=str(tmp_path), datasets=["bridge_orig"])
    with pytest.raises(
        DataValidationError,
        match=r"dataset 'bridge_orig': registered but not "
        r"converted",
    ):
        make_dataset(cfg, WordTokenizer(), seed=0)
    with pytest.raises(DataValidationError, match=r"dataset 'my_robot' is not in the registry"):
        get_spec("my_robot")
    with pytest.raises(DataValidationError, match=r"data mix 'magic_soup' unknown"):
        make_dataset(
            DataConfig.tiny(data_dir=str(tmp_path), mix="magic_soup"), WordTokenizer(), seed=0
        )


def test_missing_key_named(taco_tfds, tmp_path):
    spec = dict(get_spec("taco_play").to_dict(), images={"primary": "rgb_static_0"})
    with pytest.raises(
        DataValidationError,
        match=r"dataset 'taco_play' key "
        r"'observation/rgb_static_0': the builder "
        r"declares no such step feature",
    ):
        convert_rlds(str(taco_tfds), "taco_play", str(tmp_path), spec=spec, progress=False)
    steps = {
        "is_first": np.zeros(2, bool),
        "action": np.zeros((2, 7), np.float32),
        "observation": {"image": np.zeros((2, 4, 4, 3), np.uint8)},
    }
    with pytest.raises(
        DataValidationError,
        match=r"dataset 'toto' episode 3 key "
        r"'action/world_vector': missing key "
        r"'action/world_vector'",
    ):
        standardize_episode(steps, get_spec("toto"), episode=3)


def test_wrong_dtype_and_shape_named(taco_tfds, tmp_path):
    spec = dict(get_spec("taco_play").to_dict(), images={"primary": "depth_static"})
    with pytest.raises(
        DataValidationError,
        match=r"dataset 'taco_play' key "
        r"'observation/depth_static': expected a uint8 "
        r"image \(H, W, 3\), declared Tensor "
        r"\(150, 200\) float32",
    ):
        convert_rlds(str(taco_tfds), "taco_play", str(tmp_path), spec=spec, progress=False)
    spec = DatasetSpec(
        name="five_dof", images={"primary": "image"}, arm=("action[:5]",), gripper="action[6]"
    )
    steps = {
        "is_first": np.zeros(2, bool),
        "action": np.zeros((2, 7), np.float32),
        "observation": {"image": np.zeros((2, 4, 4, 3), np.uint8)},
    }
    with pytest.raises(
        DataValidationError,
        match=r"dataset 'five_dof' episode 0 key 'action': "
        r"arm fields \['action\[:5\]'\] give 5 dims, "
        r"expected 6",
    ):
        standardize_episode(steps, spec, episode=0)
    steps["observation"]["image"] = np.zeros((2, 4, 4), np.float32)
    spec = DatasetSpec(
        name="flat",
        images={"primary": "image"},
        arm=("action[:6]",),
        gripper="action[6]",
        language="",
    )
    with pytest.raises(
        DataValidationError,
        match=r"dataset 'flat' episode 0 key "
        r"'observation/image': expected uint8 images "
        r"or encoded bytes, got dtype float32",
    ):
        standardize_episode(steps, spec, episode=0)


def test_empty_episode_named(taco_tfds, tmp_path):
    with pytest.raises(
        DataValidationError,
        match=r"dataset 'taco_empty' split 'train' episode "
        r"\d: empty episode \(0 steps\)",
    ):
        convert_rlds(str(taco_tfds), "taco_empty", str(tmp_path), spec="taco_play", progress=False)


def test_nan_action_named(taco_tfds, tmp_path):
    with pytest.raises(
        DataValidationError,
        match=r"dataset 'taco_nan' episode \d key 'action': "
        r"non-finite value nan at step 1, dim 2",
    ):
        convert_rlds(str(taco_tfds), "taco_nan", str(tmp_path), spec="taco_play", progress=False)
    # a store written by other means is re-checked when the pipeline is built
    action = np.zeros((4, 7), np.float32)
    action[2, 4] = np.inf
    cfg = _store(tmp_path, name="bad", action=action)
    with pytest.raises(
        DataValidationError,
        match=r"dataset 'bad' split 'train' episode 1 key "
        r"'action': non-finite value inf at step 2, "
        r"dim 4",
    ):
        make_dataset(cfg, WordTokenizer(), seed=0)


def test_instruction_that_tokenises_to_nothing(tmp_path):
    cfg = _store(tmp_path, language="?! ...")
    with pytest.raises(
        DataValidationError,
        match=r"dataset 'toy' episode 1 key 'language': "
        r"instruction '\?! \.\.\.' tokenises to "
        r"nothing",
    ):
        make_dataset(cfg, WordTokenizer(), seed=0)


def test_overlong_and_empty_instructions(tmp_path):
    cfg = _store(tmp_path / "a", language=" ".join(["word"] * 12))
    with pytest.raises(
        DataValidationError,
        match=r"dataset 'toy' episode 1 key 'language': "
        r"prompt .* does not fit "
        r"config.data.text_length=16",
    ):
        make_dataset(cfg, WordTokenizer(), seed=0)
    cfg = _store(tmp_path / "b", language="  ")
    with pytest.raises(
        DataValidationError,
        match=r"dataset 'toy' split 'train' episode 1 key "
        r"'language': empty instruction \(1 such "
        r"episodes; set config.data.skip_unlabeled",
    ):
        make_dataset(cfg, WordTokenizer(), seed=0)
    import dataclasses

    it, info = make_dataset(dataclasses.replace(cfg, skip_unlabeled=True), WordTokenizer(), seed=0)
    assert info.report[0]["skipped_unlabeled"] == 1 and info.report[0]["episodes"] == 1


def test_missing_view_and_depth_named(tmp_path):
    import dataclasses

    cfg = _store(tmp_path)
    with pytest.raises(
        DataValidationError,
        match=r"dataset 'toy' split 'train' key "
        r"'image_wrist': config.data.views asks for "
        r"\['primary', 'wrist'\] but the dataset has "
        r"cameras \['primary'\]",
    ):
        make_dataset(dataclasses.replace(cfg, views=("primary", "wrist")), WordTokenizer(), seed=0)
    it, _ = make_dataset(
        dataclasses.replace(cfg, views=("primary", "wrist"), missing_view="zeros"),
        WordTokenizer(),
        seed=0,
    )
    assert not next(it)["image_wrist"].any()
    with pytest.raises(
        DataValidationError,
        match=r"dataset 'toy' split 'train' key "
        r"'depth_primary': config.data.load_depth is "
        r"on but the dataset has no primary depth",
    ):
        make_dataset(dataclasses.replace(cfg, load_depth=True), WordTokenizer(), seed=0)


def test_bad_spec_rejected():
    with pytest.raises(DataValidationError, match=r"dataset spec 'x': unknown keys \['camera'\]"):
        DatasetSpec.from_dict(
            {"name": "x", "camera": "image", "images": {}, "arm": [], "gripper": "a"}
        )
    with pytest.raises(DataValidationError, match=r"gripper_rule 'flip' unknown"):
        DatasetSpec(
            name="x",
            images={"primary": "im"},
            arm=("action[:6]",),
            gripper="action[6]",
            gripper_rule="flip",
        )


def test_with_the_project_tokenizer(tmp_path):
    """falcon_jax.models.vlm.tokenizer rejects empty text and exposes its special ids: prompts
    are tokenised with it, and an instruction of unknown words only is reported as empty."""
    from falcon_jax.data import falcon_prompt
    from falcon_jax.models.vlm.tokenizer import WordTokenizer as ProjectWordTokenizer

    tok = ProjectWordTokenizer.build(["<grounding>An image of a robot", "pick it", "good one"])
    cfg = _store(tmp_path / "ok", language="pick it")
    it, _ = make_dataset(cfg, tok, seed=0)
    b = next(it)
    want = {tuple(tok.batch([falcon_prompt(t)], 16)[0][0]) for t in ("pick it", "good one")}
    assert {tuple(r) for r in b["text_ids"]} <= want
    cfg = _store(tmp_path / "unk", language="zzz qqq")
    with pytest.raises(
        DataValidationError,
        match=r"dataset 'toy' episode 1 key 'language': "
        r"instruction 'zzz qqq' tokenises to nothing "
        r"\(only special tokens\)",
    ):
        make_dataset(cfg, tok, seed=0)

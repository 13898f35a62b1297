"""Every construction-time validation error, with the dataset / episode / key it names."""

from __future__ import annotations

import dataclasses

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


def _rejects(message: str, build, *args, **kw) -> None:
    """``build(*args, **kw)`` raises a DataValidationError whose text matches regex ``message``."""
    with pytest.raises(DataValidationError, match=message):
        build(*args, **kw)


def _pipeline(cfg, tokenizer=None, **changes):
    """make_dataset of ``cfg`` (with ``changes``) and the word tokenizer, seed 0."""
    return make_dataset(dataclasses.replace(cfg, **changes), tokenizer or WordTokenizer(), seed=0)


def _two_steps(image):
    """Batched RLDS steps of two zero 7-D actions and the image array ``image``."""
    return {
        "is_first": np.zeros(2, bool),
        "action": np.zeros((2, 7), np.float32),
        "observation": {"image": image},
    }


def test_missing_data_dir(tmp_path):
    cfg = DataConfig.tiny(data_dir=str(tmp_path / "nowhere"), datasets=["toy"])
    _rejects(r"config.data.data_dir '.*nowhere' does not exist", _pipeline, cfg)
    _rejects(
        r"dataset 'taco_play': data dir '.*nowhere' does not exist",
        convert_rlds,
        str(tmp_path / "nowhere"),
        "taco_play",
        str(tmp_path / "out"),
    )


def test_unknown_dataset_name(tmp_path):
    _store(tmp_path)
    cfg = DataConfig.tiny(data_dir=str(tmp_path), datasets=["bridge_origg"])
    _rejects(
        r"dataset 'bridge_origg': unknown dataset — not converted under data_dir .* \(has "
        r"\['toy'\]\) and not in the registry",
        _pipeline,
        cfg,
    )
    cfg = DataConfig.tiny(data_dir=str(tmp_path), datasets=["bridge_orig"])
    _rejects(r"dataset 'bridge_orig': registered but not converted", _pipeline, cfg)
    _rejects(r"dataset 'my_robot' is not in the registry", get_spec, "my_robot")
    cfg = DataConfig.tiny(data_dir=str(tmp_path), mix="magic_soup")
    _rejects(r"data mix 'magic_soup' unknown", _pipeline, cfg)


_TACO_SPEC = get_spec("taco_play").to_dict()


@pytest.mark.parametrize(
    "name, spec, message",
    [
        (  # a key the builder lacks
            "taco_play",
            {**_TACO_SPEC, "images": {"primary": "rgb_static_0"}},
            r"dataset 'taco_play' key 'observation/rgb_static_0': the builder declares no such "
            r"step feature",
        ),
        (  # a depth tensor named as a camera
            "taco_play",
            {**_TACO_SPEC, "images": {"primary": "depth_static"}},
            r"dataset 'taco_play' key 'observation/depth_static': expected a uint8 image "
            r"\(H, W, 3\), declared Tensor \(150, 200\) float32",
        ),
        (
            "taco_empty",
            "taco_play",
            r"dataset 'taco_empty' split 'train' episode \d: empty episode \(0 steps\)",
        ),
        (
            "taco_nan",
            "taco_play",
            r"dataset 'taco_nan' episode \d key 'action': non-finite value nan at step 1, dim 2",
        ),
    ],
)
def test_conversion_error_named(taco_tfds, tmp_path, name, spec, message):
    """convert_rlds of a builder ``name`` of the taco_play schema with ``spec``."""
    _rejects(message, convert_rlds, str(taco_tfds), name, str(tmp_path), spec=spec, progress=False)


def test_missing_key_named():
    _rejects(
        r"dataset 'toto' episode 3 key 'action/world_vector': missing key 'action/world_vector'",
        standardize_episode,
        _two_steps(np.zeros((2, 4, 4, 3), np.uint8)),
        get_spec("toto"),
        episode=3,
    )


def test_wrong_dtype_and_shape_named():
    spec = DatasetSpec(
        name="five_dof", images={"primary": "image"}, arm=("action[:5]",), gripper="action[6]"
    )
    _rejects(
        r"dataset 'five_dof' episode 0 key 'action': arm fields \['action\[:5\]'\] give 5 dims, "
        r"expected 6",
        standardize_episode,
        _two_steps(np.zeros((2, 4, 4, 3), np.uint8)),
        spec,
        episode=0,
    )
    spec = DatasetSpec(
        name="flat",
        images={"primary": "image"},
        arm=("action[:6]",),
        gripper="action[6]",
        language="",
    )
    _rejects(
        r"dataset 'flat' episode 0 key 'observation/image': expected uint8 images or encoded "
        r"bytes, got dtype float32",
        standardize_episode,
        _two_steps(np.zeros((2, 4, 4), np.float32)),
        spec,
        episode=0,
    )


def test_nan_action_in_a_store_named(tmp_path):
    # a store written by other means is re-checked when the pipeline is built
    action = np.zeros((4, 7), np.float32)
    action[2, 4] = np.inf
    cfg = _store(tmp_path, name="bad", action=action)
    _rejects(
        r"dataset 'bad' split 'train' episode 1 key 'action': non-finite value inf at step 2, "
        r"dim 4",
        _pipeline,
        cfg,
    )


def test_instruction_that_tokenises_to_nothing(tmp_path):
    cfg = _store(tmp_path, language="?! ...")
    _rejects(
        r"dataset 'toy' episode 1 key 'language': instruction '\?! \.\.\.' tokenises to nothing",
        _pipeline,
        cfg,
    )


def test_overlong_and_empty_instructions(tmp_path):
    cfg = _store(tmp_path / "a", language=" ".join(["word"] * 12))
    _rejects(
        r"dataset 'toy' episode 1 key 'language': prompt .* does not fit "
        r"config.data.text_length=16",
        _pipeline,
        cfg,
    )
    cfg = _store(tmp_path / "b", language="  ")
    _rejects(
        r"dataset 'toy' split 'train' episode 1 key 'language': empty instruction \(1 such "
        r"episodes; set config.data.skip_unlabeled",
        _pipeline,
        cfg,
    )
    it, info = _pipeline(cfg, skip_unlabeled=True)
    assert info.report[0]["skipped_unlabeled"] == 1 and info.report[0]["episodes"] == 1


def test_missing_view_and_depth_named(tmp_path):
    cfg = _store(tmp_path)
    _rejects(
        r"dataset 'toy' split 'train' key 'image_wrist': config.data.views asks for "
        r"\['primary', 'wrist'\] but the dataset has cameras \['primary'\]",
        _pipeline,
        cfg,
        views=("primary", "wrist"),
    )
    it, _ = _pipeline(cfg, views=("primary", "wrist"), missing_view="zeros")
    assert not next(it)["image_wrist"].any()
    _rejects(
        r"dataset 'toy' split 'train' key 'depth_primary': config.data.load_depth is on but the "
        r"dataset has no primary depth",
        _pipeline,
        cfg,
        load_depth=True,
    )


def test_bad_spec_rejected():
    _rejects(
        r"dataset spec 'x': unknown keys \['camera'\]",
        DatasetSpec.from_dict,
        {"name": "x", "camera": "image", "images": {}, "arm": [], "gripper": "a"},
    )
    _rejects(
        r"gripper_rule 'flip' unknown",
        DatasetSpec,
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
    it, _ = _pipeline(cfg, tok)
    b = next(it)
    want = {tuple(tok.batch([falcon_prompt(t)], 16)[0][0]) for t in ("pick it", "good one")}
    assert {tuple(r) for r in b["text_ids"]} <= want
    cfg = _store(tmp_path / "unk", language="zzz qqq")
    _rejects(
        r"dataset 'toy' episode 1 key 'language': instruction 'zzz qqq' tokenises to nothing "
        r"\(only special tokens\)",
        _pipeline,
        cfg,
        tok,
    )

"""Shared helpers of the data tests (no tests here): a stand-in tokenizer, TFDS builders with the
feature structures the real OXE builders declare, and in-memory episodes."""

from __future__ import annotations

import zlib

import numpy as np

from falcon_jax.data.transforms import StandardEpisode


class WordTokenizer:
    """Stand-in for the Kosmos tokenizer: ``batch(texts, max_length) -> (ids, mask)``.

    ``<s>`` = 0 … ``</s>`` = 2 around one id per alphanumeric word (punctuation-only words are
    dropped, so "?!" tokenises to nothing); raises on over-long text, like the real one.
    """

    def batch(self, texts, max_length):
        ids = np.ones((len(texts), max_length), np.int32)  # <pad> = 1
        mask = np.zeros((len(texts), max_length), bool)
        for i, text in enumerate(texts):
            words = [w for w in text.split() if any(c.isalnum() for c in w)]
            toks = [0] + [3 + zlib.crc32(w.encode()) % 5000 for w in words] + [2]
            if len(toks) > max_length:
                raise ValueError(f"text of {len(toks)} tokens exceeds max_length={max_length}")
            ids[i, : len(toks)] = toks
            mask[i, : len(toks)] = True
        return ids, mask


def toy_episode(
    rng,
    n,
    language,
    *,
    views=("primary",),
    hw=(32, 40),
    proprio_dim=5,
    depth=False,
    camera=False,
    action=None,
):
    """A StandardEpisode whose action[:, 0] = step index (easy to check windows against)."""
    if action is None:
        action = rng.normal(size=(n, 7)).astype(np.float32)
        action[:, 0] = np.arange(n)
        action[:, 6] = rng.integers(0, 2, n)
    ep = StandardEpisode(
        images={v: rng.integers(0, 256, (n, *hw, 3), dtype=np.uint8) for v in views},
        image_formats={v: "raw" for v in views},
        action=np.asarray(action, np.float32),
        proprio=rng.normal(size=(n, proprio_dim)).astype(np.float32),
        language=language,
    )
    if depth:
        ep.depth["primary"] = rng.uniform(0.5, 2.0, (n, *hw)).astype(np.float32)
        ep.depth_mask["primary"] = rng.random((n, *hw)) > 0.1
    if camera:
        k = np.array(
            [[50.0, 0, hw[1] / 2 - 0.5], [0, 50.0, hw[0] / 2 - 0.5], [0, 0, 1]], np.float32
        )
        ep.intrinsics["primary"] = np.repeat(k[None], n, 0)
        ep.extrinsics["primary"] = np.repeat(np.eye(3, 4, dtype=np.float32)[None], n, 0)
    return ep


# --------------------------------------------------------------------------- TFDS builders
def tfds_features(kind: str):
    """Feature structures as declared by the real builders (TFDS catalog / builder code)."""
    import tensorflow_datasets as tfds

    F = tfds.features
    f32 = np.float32
    if kind == "bridge_dataset":  # BridgeData V2 from the project website (bridge_orig)
        return F.FeaturesDict(
            {
                "steps": F.Dataset(
                    {
                        "observation": F.FeaturesDict(
                            {
                                **{
                                    f"image_{i}": F.Image(
                                        shape=(256, 256, 3), dtype=np.uint8, encoding_format="jpeg"
                                    )
                                    for i in range(4)
                                },
                                "state": F.Tensor(shape=(7,), dtype=f32),
                            }
                        ),
                        "action": F.Tensor(shape=(7,), dtype=f32),
                        "discount": F.Scalar(dtype=f32),
                        "reward": F.Scalar(dtype=f32),
                        "is_first": F.Scalar(dtype=np.bool_),
                        "is_last": F.Scalar(dtype=np.bool_),
                        "is_terminal": F.Scalar(dtype=np.bool_),
                        "language_instruction": F.Text(),
                        "language_embedding": F.Tensor(shape=(512,), dtype=f32),
                    }
                ),
                "episode_metadata": F.FeaturesDict(
                    {
                        "file_path": F.Text(),
                        **{f"has_image_{i}": F.Scalar(dtype=np.bool_) for i in range(4)},
                        "has_language": F.Scalar(dtype=np.bool_),
                    }
                ),
            }
        )
    if kind == "fractal20220817_data":
        return F.FeaturesDict(
            {
                "steps": F.Dataset(
                    {
                        "action": F.FeaturesDict(
                            {
                                "base_displacement_vector": F.Tensor(shape=(2,), dtype=f32),
                                "base_displacement_vertical_rotation": F.Tensor(
                                    shape=(1,), dtype=f32
                                ),
                                "gripper_closedness_action": F.Tensor(shape=(1,), dtype=f32),
                                "rotation_delta": F.Tensor(shape=(3,), dtype=f32),
                                "terminate_episode": F.Tensor(shape=(3,), dtype=np.int32),
                                "world_vector": F.Tensor(shape=(3,), dtype=f32),
                            }
                        ),
                        "is_first": np.bool_,
                        "is_last": np.bool_,
                        "is_terminal": np.bool_,
                        "observation": F.FeaturesDict(
                            {
                                "base_pose_tool_reached": F.Tensor(shape=(7,), dtype=f32),
                                "gripper_closed": F.Tensor(shape=(1,), dtype=f32),
                                "gripper_closedness_commanded": F.Tensor(shape=(1,), dtype=f32),
                                "height_to_bottom": F.Tensor(shape=(1,), dtype=f32),
                                "image": F.Image(
                                    shape=(256, 320, 3), dtype=np.uint8, encoding_format="jpeg"
                                ),
                                "natural_language_embedding": F.Tensor(shape=(512,), dtype=f32),
                                "natural_language_instruction": F.Text(),
                                "orientation_box": F.Tensor(shape=(2, 3), dtype=f32),
                                "orientation_start": F.Tensor(shape=(4,), dtype=f32),
                                "robot_orientation_positions_box": F.Tensor(
                                    shape=(3, 3), dtype=f32
                                ),
                                "rotation_delta_to_go": F.Tensor(shape=(3,), dtype=f32),
                                "src_rotation": F.Tensor(shape=(4,), dtype=f32),
                                "vector_to_go": F.Tensor(shape=(3,), dtype=f32),
                                "workspace_bounds": F.Tensor(shape=(3, 3), dtype=f32),
                            }
                        ),
                        "reward": F.Scalar(dtype=f32),
                    }
                )
            }
        )
    if kind == "taco_play":
        return F.FeaturesDict(
            {
                "steps": F.Dataset(
                    {
                        "action": F.FeaturesDict(
                            {
                                "actions": F.Tensor(shape=(7,), dtype=f32),
                                "rel_actions_gripper": F.Tensor(shape=(7,), dtype=f32),
                                "rel_actions_world": F.Tensor(shape=(7,), dtype=f32),
                                "terminate_episode": F.Scalar(dtype=f32),
                            }
                        ),
                        "is_first": np.bool_,
                        "is_last": np.bool_,
                        "is_terminal": np.bool_,
                        "observation": F.FeaturesDict(
                            {
                                "depth_gripper": F.Tensor(shape=(84, 84), dtype=f32),
                                "depth_static": F.Tensor(shape=(150, 200), dtype=f32),
                                "natural_language_embedding": F.Tensor(shape=(512,), dtype=f32),
                                "natural_language_instruction": F.Text(),
                                "rgb_gripper": F.Image(
                                    shape=(84, 84, 3), dtype=np.uint8, encoding_format="jpeg"
                                ),
                                "rgb_static": F.Image(
                                    shape=(150, 200, 3), dtype=np.uint8, encoding_format="jpeg"
                                ),
                                "robot_obs": F.Tensor(shape=(15,), dtype=f32),
                                "structured_language_instruction": F.Text(),
                            }
                        ),
                        "reward": F.Scalar(dtype=f32),
                    }
                )
            }
        )
    if kind == "falcon_sim":  # docs/design.md "Simulated RLDS schema"
        return F.FeaturesDict(
            {
                "steps": F.Dataset(
                    {
                        "observation": F.FeaturesDict(
                            {
                                "image": F.Image(shape=(48, 64, 3), dtype=np.uint8),
                                "wrist_image": F.Image(shape=(48, 64, 3), dtype=np.uint8),
                                "depth": F.Tensor(shape=(48, 64), dtype=f32),
                                "depth_mask": F.Tensor(shape=(48, 64), dtype=np.bool_),
                                "state": F.Tensor(shape=(8,), dtype=f32),
                                "intrinsics": F.Tensor(shape=(3, 3), dtype=f32),
                                "extrinsics": F.Tensor(shape=(3, 4), dtype=f32),
                            }
                        ),
                        "action": F.Tensor(shape=(7,), dtype=f32),
                        "language_instruction": F.Text(),
                        "reward": F.Scalar(dtype=f32),
                        "discount": F.Scalar(dtype=f32),
                        "is_first": F.Scalar(dtype=np.bool_),
                        "is_last": F.Scalar(dtype=np.bool_),
                        "is_terminal": F.Scalar(dtype=np.bool_),
                    }
                ),
                "episode_metadata": F.FeaturesDict(
                    {
                        "task": F.Text(),
                        "variation": F.Text(),
                        "seed": F.Scalar(dtype=np.int64),
                        "success": F.Scalar(dtype=np.bool_),
                    }
                ),
            }
        )
    raise KeyError(kind)


def _flags(i, n):
    return {"is_first": i == 0, "is_last": i == n - 1, "is_terminal": i == n - 1}


def _img(rng, shape):
    """Smooth images (JPEG-friendly) with a per-frame offset."""
    h, w, _ = shape
    y, x = np.mgrid[0:h, 0:w]
    base = np.stack(
        [
            x * 255 // max(w - 1, 1),
            y * 255 // max(h - 1, 1),
            np.full_like(x, int(rng.integers(0, 255))),
        ],
        -1,
    )
    return base.astype(np.uint8)


def make_raw_episode(kind: str, rng, n: int, instruction: str, **over):
    """Raw RLDS episode (list of step dicts) in the schema of ``kind`` plus the raw arrays the
    test checks against."""
    f32 = np.float32
    raw = {}
    steps = []
    if kind == "bridge_dataset":
        state = rng.normal(size=(n, 7)).astype(f32)
        action = rng.normal(size=(n, 7)).astype(f32)
        action[0] = 0.0
        action[:, 6] = over.get("gripper", rng.choice([0.0, 1.0, 0.5], n)).astype(f32)
        raw.update(state=state, action=action)
        for i in range(n):
            steps.append(
                {
                    "observation": {
                        **{f"image_{k}": _img(rng, (256, 256, 3)) for k in range(4)},
                        "state": state[i],
                    },
                    "action": action[i],
                    "discount": 1.0,
                    "reward": 0.0,
                    **_flags(i, n),
                    "language_instruction": instruction,
                    "language_embedding": np.zeros(512, f32),
                }
            )
        return {
            "steps": steps,
            "episode_metadata": {
                "file_path": "x",
                **{f"has_image_{k}": True for k in range(4)},
                "has_language": bool(instruction),
            },
        }, raw
    if kind == "fractal20220817_data":
        wv = rng.normal(size=(n, 3)).astype(f32)
        rd = rng.normal(size=(n, 3)).astype(f32)
        g = over.get("gripper", np.zeros(n)).astype(f32)[:, None]
        pose = rng.normal(size=(n, 7)).astype(f32)
        closed = rng.integers(0, 2, (n, 1)).astype(f32)
        raw.update(world_vector=wv, rotation_delta=rd, gripper=g, pose=pose, closed=closed)
        for i in range(n):
            steps.append(
                {
                    "action": {
                        "base_displacement_vector": np.zeros(2, f32),
                        "base_displacement_vertical_rotation": np.zeros(1, f32),
                        "gripper_closedness_action": g[i],
                        "rotation_delta": rd[i],
                        "terminate_episode": np.array([0, 1, 0], np.int32),
                        "world_vector": wv[i],
                    },
                    **_flags(i, n),
                    "observation": {
                        "base_pose_tool_reached": pose[i],
                        "gripper_closed": closed[i],
                        "gripper_closedness_commanded": g[i],
                        "height_to_bottom": np.ones(1, f32),
                        "image": _img(rng, (256, 320, 3)),
                        "natural_language_embedding": np.zeros(512, f32),
                        "natural_language_instruction": instruction,
                        "orientation_box": np.zeros((2, 3), f32),
                        "orientation_start": np.zeros(4, f32),
                        "robot_orientation_positions_box": np.zeros((3, 3), f32),
                        "rotation_delta_to_go": np.zeros(3, f32),
                        "src_rotation": np.zeros(4, f32),
                        "vector_to_go": np.zeros(3, f32),
                        "workspace_bounds": np.zeros((3, 3), f32),
                    },
                    "reward": 0.0,
                }
            )
        return {"steps": steps}, raw
    if kind == "taco_play":
        rel = rng.normal(size=(n, 7)).astype(f32)
        rel[:, 6] = rng.choice([-1.0, 1.0], n)
        if "nan_at" in over:
            rel[over["nan_at"], 2] = np.nan
        robot_obs = rng.normal(size=(n, 15)).astype(f32)
        depth = rng.uniform(0.3, 3.0, (n, 150, 200)).astype(f32)
        raw.update(rel=rel, robot_obs=robot_obs, depth=depth)
        for i in range(n):
            steps.append(
                {
                    "action": {
                        "actions": np.zeros(7, f32),
                        "rel_actions_gripper": np.zeros(7, f32),
                        "rel_actions_world": rel[i],
                        "terminate_episode": 0.0,
                    },
                    **_flags(i, n),
                    "observation": {
                        "depth_gripper": np.zeros((84, 84), f32),
                        "depth_static": depth[i],
                        "natural_language_embedding": np.zeros(512, f32),
                        "natural_language_instruction": instruction,
                        "rgb_gripper": _img(rng, (84, 84, 3)),
                        "rgb_static": _img(rng, (150, 200, 3)),
                        "robot_obs": robot_obs[i],
                        "structured_language_instruction": instruction,
                    },
                    "reward": 0.0,
                }
            )
        return {"steps": steps}, raw
    if kind == "falcon_sim":
        action = rng.uniform(-1, 1, (n, 7)).astype(f32)
        action[:, 6] = rng.choice([-1.0, 1.0], n)
        state = rng.normal(size=(n, 8)).astype(f32)
        k = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]], f32)
        raw.update(action=action, state=state, k=k)
        for i in range(n):
            steps.append(
                {
                    "observation": {
                        "image": _img(rng, (48, 64, 3)),
                        "wrist_image": _img(rng, (48, 64, 3)),
                        "depth": np.full((48, 64), 1.5, f32),
                        "depth_mask": np.ones((48, 64), bool),
                        "state": state[i],
                        "intrinsics": k,
                        "extrinsics": np.eye(3, 4, dtype=f32),
                    },
                    "action": action[i],
                    "language_instruction": instruction,
                    "reward": 0.0,
                    "discount": 1.0,
                    **_flags(i, n),
                }
            )
        return {
            "steps": steps,
            "episode_metadata": {"task": "pick", "variation": "a", "seed": 0, "success": True},
        }, raw
    raise KeyError(kind)


def build_tfds(data_dir, kind, episodes, *, name=None, split="train"):
    """Writes ``episodes`` (raw dicts) as a TFDS dataset ``name`` (default: ``kind``).

    Keys keep file order: "00000", "00001", … (TFDS shuffles by key hash, so the test reads
    episodes back by their instruction, not by position)."""
    from falcon_jax.data import rlds_reader

    rlds_reader._tf()
    import tensorflow_datasets as tfds

    return tfds.dataset_builders.store_as_tfds_dataset(
        name=name or kind,
        version="0.1.0",
        features=tfds_features(kind),
        split_datasets={split: [(f"{i:05d}", ep) for i, ep in enumerate(episodes)]},
        data_dir=str(data_dir),
        disable_shuffling=True,
    )

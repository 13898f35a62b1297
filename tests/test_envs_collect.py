"""The collector writes the simulated RLDS schema and reads back through TFDS."""

import numpy as np
import pytest

from falcon_jax.envs import collect as C


@pytest.mark.slow
def test_collect_reads_back_with_documented_schema(tmp_path):
    summary = C.collect(
        ["light_on", "open_drawer"],
        2,
        str(tmp_path),
        resolution=56,
        seed=1,
        batch_size=4,
        keep_failures=True,
        progress=False,
    )
    assert summary["episodes"] == 4 and summary["written"] == 4
    assert set(summary["per_task"]) == {"light_on", "open_drawer"}
    tfds = C._import_tfds()
    builder = tfds.builder_from_directory(str(tmp_path / "falcon_sim" / "1.0.0"))
    ds = builder.as_dataset(split="train")
    n_frames = 0
    for ep in tfds.as_numpy(ds):
        meta = ep["episode_metadata"]
        assert meta["task"].decode() in ("light_on", "open_drawer")
        assert meta["variation"].decode() == "default"
        steps = list(ep["steps"])
        n_frames += len(steps)
        s0 = steps[0]
        obs = s0["observation"]
        assert obs["image"].shape == (56, 56, 3) and obs["image"].dtype == np.uint8
        assert obs["wrist_image"].shape == (56, 56, 3) and obs["wrist_image"].dtype == np.uint8
        assert obs["depth"].shape == (56, 56) and obs["depth"].dtype == np.float32
        assert obs["depth_mask"].shape == (56, 56) and obs["depth_mask"].dtype == np.bool_
        assert obs["state"].shape == (8,) and obs["intrinsics"].shape == (3, 3)
        assert obs["extrinsics"].shape == (3, 4)
        assert s0["action"].shape == (7,) and s0["action"].dtype == np.float32
        assert s0["is_first"] and steps[-1]["is_last"] and not steps[0]["is_last"]
        assert bool(steps[-1]["is_terminal"]) == bool(meta["success"])
        assert s0["language_instruction"].decode() in (
            "turn on the light",
            "switch the light on",
            "press the button to turn on the light",
            "turn the lamp on",
            "open the drawer",
            "pull the drawer open",
            "slide the drawer out",
            "pull out the drawer",
        )
        assert set(np.unique([s["action"][6] for s in steps])) <= {-1.0, 1.0}
    assert n_frames == summary["frames"]
    with pytest.raises(ValueError, match="already exists"):
        C.collect(["lift"], 1, str(tmp_path))
    with pytest.raises(ValueError, match="unknown task 'juggle'"):
        C.collect(["juggle"], 1, str(tmp_path / "other"))

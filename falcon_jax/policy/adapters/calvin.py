"""CALVIN ↔ FALCON, as the official FALCON wrapper does it.

Official code: ``eval/calvin/model_wrapper.py`` (``CustomModel.preprocess_esm`` / ``step`` /
``ensemble_action`` / ``reset``), ``falcon/data/data_utils.py:process_sequence_data`` and the
rollout loops of ``eval/calvin/evaluate_ddp-v2.py`` (FALCON-VLA/FALCON d22d7b3):

1. **Observation.** ``rgb_obs.rgb_static`` (200 × 200) is the third view and
   ``rgb_obs.rgb_gripper`` (84 × 84) the wrist view (``use_hand_rgb`` checkpoints); both are
   resized to the model's square with PIL bicubic (the VLM's ``T.Resize`` on a PIL image). The
   ESM sees the same bicubic resize of the static frame (``process_sequence_data``: the crop
   around the centred principal point keeps the whole frame), with 0–255 pixels (B1, the
   checkpoint's ``esm_pixel_range``). Depth (checkpoints conditioned on it):
   ``depth_obs.depth_static`` with non-finite values set to 0, resized with OpenCV's
   ``INTER_NEAREST`` rule (source index ⌊i · 1/(out/in)⌋, not the pixel-centre rule of the data
   pipeline), and an all-true validity mask (the wrapper's ``point_masks`` are ones, zeroed
   holes included). Camera intrinsics / extrinsics are never given to the model. The adapter
   hands the policy frames already at the model's size.
2. **Chunk → action** (the policy, with :meth:`CalvinAdapter.execution_config`): ``--act_chunk``
   (the official script's default, FC heads): the whole chunk, executed open-loop; otherwise
   (LSTM heads) one policy call per step executing action 0 of the newest chunk — the wrapper's
   "ensemble" keeps 1 chunk (B10). Arm un-normalised with ``norm_action`` ±0.65 (the converted
   checkpoint's statistics); gripper +1 when ``sigmoid(logit) > 0.5`` else −1.
3. **Benchmark action**: the 7-d relative action, (7,) per step or (C, 7) per chunk, float64.
4. **Reset** at every sub-task of a chain (CALVIN resets the model before each instruction).

CLI (needs ``calvin_env`` and ``calvin_agent`` from the CALVIN repository, and its dataset's
``validation`` folder)::

    python -m falcon_jax.policy.adapters.calvin --checkpoint DIR --task ABC_D \
        --dataset_path /data/calvin/task_ABC_D --calvin_conf /src/calvin/calvin_models/conf
"""

from __future__ import annotations

import json
import sys
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from falcon_jax.data.inputs import OBSERVATION_KEYS, ModelInputs, view_pixels
from falcon_jax.policy.adapters import common
from falcon_jax.policy.adapters.common import AdapterError
from falcon_jax.policy.executor import ExecutionConfig

EP_LEN = 360  # env steps per sub-task, one policy call per step
EP_LEN_CHUNK = 36  # policy calls per sub-task with --act_chunk (each executes a whole chunk)
CALVIN_VIEWS = {"primary": "rgb_static", "wrist": "rgb_gripper"}


def nearest_resize_opencv(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W) → ``size`` (H', W') by OpenCV's ``INTER_NEAREST`` (``cv2.resize`` with a target
    size): output pixel (y, x) copies source (⌊y · 1/(H'/H)⌋, ⌊x · 1/(W'/W)⌋), clamped."""
    h0, w0 = depth.shape
    h, w = size
    ys = np.minimum(np.floor(np.arange(h) * (1.0 / (h / h0))).astype(np.int64), h0 - 1)
    xs = np.minimum(np.floor(np.arange(w) * (1.0 / (w / w0))).astype(np.int64), w0 - 1)
    return depth[ys[:, None], xs[None, :]]


class CalvinAdapter:
    """CALVIN observation → policy inputs, policy actions → CALVIN's relative action.

    Args:
      inputs: the checkpoint's ``inputs`` asset.
      act_chunk: execute whole chunks (official ``--act_chunk``) instead of one action per call.

    ``observation(raw)``: ``raw`` = CALVIN's observation (``rgb_obs``: ``rgb_static`` (H, W, 3)
    uint8, ``rgb_gripper``; ``depth_obs``: ``depth_static`` (H, W) float) plus
    ``"instruction"`` → (``{"image", "wrist_image", "depth", "depth_mask"}`` at the model's size
    with a batch axis of 1 — the keys the checkpoint uses —, instruction). ``action(out)``: the
    policy's (1, k, 7) → (7,) (per step) or (C, 7) (``act_chunk``) float64 for ``env.step``.
    """

    def __init__(self, inputs: ModelInputs, *, act_chunk: bool):
        if not isinstance(inputs, ModelInputs):
            raise TypeError(f"inputs: expected a ModelInputs, got {type(inputs).__name__}")
        extra = [v for v in inputs.views if v not in CALVIN_VIEWS]
        if extra:
            raise AdapterError(
                f"inputs.views has {extra}: CALVIN has the static ('primary') and gripper "
                "('wrist') cameras only"
            )
        if inputs.use_camera:
            raise AdapterError(
                "the checkpoint's ESM is conditioned on the camera pose (use_camera=True), which "
                "the official CALVIN wrapper never passes to the model"
            )
        self.inputs = inputs
        self.act_chunk = bool(act_chunk)
        self.reset()

    def execution_config(self) -> ExecutionConfig:
        if self.act_chunk:
            return ExecutionConfig(mode="chunk")
        return ExecutionConfig(mode="ensemble", ensemble_size=1)  # B10: a 1-chunk "ensemble"

    def check_policy(self, policy: Any) -> None:
        common.check_execution(policy, self.execution_config(), "CALVIN")

    def reset(self) -> None:
        self._instruction: str | None = None
        self.new_episode = True

    def observation(self, raw: Mapping[str, Any]) -> tuple[dict, str]:
        if not isinstance(raw, Mapping):
            raise AdapterError(f"observation: expected a mapping, got {type(raw).__name__}")
        instruction = common.check_instruction(raw)
        rgb = raw.get("rgb_obs")
        if not isinstance(rgb, Mapping):
            raise AdapterError(
                f"observation has no 'rgb_obs' mapping (CALVIN's camera images); got keys {sorted(raw)}"
            )
        obs: dict[str, np.ndarray] = {}
        for view in self.inputs.views:
            key = CALVIN_VIEWS[view]
            if key not in rgb:
                raise AdapterError(
                    f"this checkpoint reads the {view!r} view: observation['rgb_obs'] needs "
                    f"{key!r}; got {sorted(rgb)}"
                )
            frame = common.check_frame(rgb[key], f"observation['rgb_obs'][{key!r}]")
            obs[OBSERVATION_KEYS[view]] = view_pixels(frame, self.inputs.image_sizes[view])[None]
        if self.inputs.use_depth:
            depth_obs = raw.get("depth_obs")
            depth = depth_obs.get("depth_static") if isinstance(depth_obs, Mapping) else None
            if depth is None:
                raise AdapterError(
                    "this checkpoint's ESM is conditioned on depth: observation['depth_obs'] "
                    "needs 'depth_static'"
                )
            depth = np.asarray(depth, np.float32)
            static_hw = np.shape(rgb["rgb_static"])[:2]
            if depth.shape != static_hw:
                raise AdapterError(
                    f"observation['depth_obs']['depth_static']: expected {static_hw} (the static "
                    f"camera's pixels), got shape {depth.shape}"
                )
            depth = np.where(np.isfinite(depth), depth, np.float32(0.0))
            if (depth < 0).any():
                raise AdapterError("observation['depth_obs']['depth_static'] has negative depth")
            size = self.inputs.image_sizes["primary"]
            obs["depth"] = nearest_resize_opencv(depth, size)[None]
            obs["depth_mask"] = np.ones((1, *size), bool)
        # the evaluator resets the model before every sub-task; a new instruction is one too
        self.new_episode = self._instruction is None or instruction != self._instruction
        self._instruction = instruction
        return obs, instruction

    def action(self, policy_output: Any) -> np.ndarray:
        rows = self.inputs.chunk if self.act_chunk else 1
        a = common.action_rows(policy_output, rows=rows, where="CalvinAdapter.action")
        return a if self.act_chunk else a[0]


# ----------------------------------------------------------------------------- rollouts


def rollout(env, agent: common.AdaptedPolicy, instruction: str, task_oracle, subtask: str) -> bool:
    """One sub-task in the official order (``rollout`` / ``rollout_act_chunk``): reset the agent,
    then act from the current observation until the oracle reports ``subtask`` solved (checked
    after every env step) or the step budget (360 steps, or 36 chunks) runs out."""
    obs = env.get_obs()
    agent.reset()
    start_info = env.get_info()
    calls = EP_LEN_CHUNK if agent.adapter.act_chunk else EP_LEN
    for _ in range(calls):
        action = agent.step({**obs, "instruction": instruction})
        for a in np.atleast_2d(action):
            obs, _, _, info = env.step(a)
            if task_oracle.get_task_info_for_set(start_info, info, {subtask}):
                return True
    return False


def evaluate_sequence(env, agent, task_oracle, initial_state, sequence, instructions, state_fn):
    """A chain of 5 sub-tasks from ``initial_state``; stops at the first failure → # solved.
    ``instructions(subtask_index, subtask)`` → the language annotation."""
    robot_obs, scene_obs = state_fn(initial_state)
    env.reset(robot_obs=robot_obs, scene_obs=scene_obs)
    solved = 0
    for i, subtask in enumerate(sequence):
        if not rollout(env, agent, instructions(i, subtask), task_oracle, subtask):
            break
        solved += 1
    return solved


CLI = common.AdapterCLI(
    module="falcon_jax.policy.adapters.calvin",
    benchmark="CALVIN",
    description="Evaluate a FALCON checkpoint on CALVIN chains with the official wrapper's semantics.",
    simulators=(
        "calvin_env.envs.play_table_env",
        "calvin_agent.evaluation.utils",
        "calvin_agent.evaluation.multistep_sequences",
        "hydra",
        "omegaconf",
    ),
    install="calvin_env and calvin_agent from the CALVIN repository (github.com/mees/calvin) "
    "and download a CALVIN dataset split",
)


def main(argv: Sequence[str] | None = None) -> int:
    parser = CLI.parser()
    parser.add_argument("--task", default="ABC_D", help="the CALVIN split, for the results file")
    parser.add_argument(
        "--dataset_path", required=True, help="dataset root with a validation/ folder"
    )
    parser.add_argument(
        "--calvin_conf", required=True, help="calvin_models/conf of the CALVIN repo"
    )
    parser.add_argument(
        "--sequences", default=None, help="eval_sequences.json (default: calvin_agent's 1000)"
    )
    parser.add_argument("--num_sequences", type=int, default=1000)
    parser.add_argument("--act_chunk", action="store_true", help="execute whole chunks (FC heads)")
    args = parser.parse_args(argv)

    simulators = CLI.import_simulators()  # before any weights are loaded
    if simulators is None:
        return 2
    play_table, calvin_utils, sequences_lib, hydra, omegaconf = simulators
    from pathlib import Path

    adapter = CalvinAdapter(CLI.checkpoint_inputs(args), act_chunk=args.act_chunk)
    agent = CLI.agent(adapter, args)
    conf = Path(args.calvin_conf)
    oracle = hydra.utils.instantiate(
        omegaconf.OmegaConf.load(conf / "callbacks/rollout/tasks/new_playtable_tasks.yaml")
    )
    annotations = omegaconf.OmegaConf.load(conf / "annotations/new_playtable_validation.yaml")
    if args.sequences:
        with open(args.sequences) as f:
            sequences = json.load(f)[: args.num_sequences]
    else:
        sequences = sequences_lib.get_sequences(args.num_sequences)
    env = play_table.get_env(Path(args.dataset_path) / "validation", show_gui=False)
    results = []
    for n, (initial_state, sequence) in enumerate(sequences):
        results.append(
            evaluate_sequence(
                env,
                agent,
                oracle,
                initial_state,
                sequence,
                lambda i, subtask: annotations[subtask][0],
                calvin_utils.get_env_state_for_initial_condition,
            )
        )
        rates = [float(np.mean([r >= k for r in results])) for k in range(1, 6)]
        print(
            f"{n + 1}/{len(sequences)}: "
            + " | ".join(f"{k + 1}/5 {r:.3f}" for k, r in enumerate(rates))
        )
    avg_len = float(np.mean(results)) if results else 0.0
    print(f"CALVIN {args.task}: average length {avg_len:.3f} over {len(results)} chains")
    CLI.write_results(args, {"task": args.task, "average_length": avg_len, "chains": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())

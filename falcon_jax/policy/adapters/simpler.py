"""SimplerEnv (Google robot, WidowX) ↔ FALCON, as the official FALCON wrapper does it.

Official code: ``eval/simpler/model_wrapper_base.py`` (``CustomModel.preprocess`` / ``step`` /
``ensemble_action`` / ``reset``), ``eval/simpler/model_wrapper.py`` (``BaseModelInference.step``
/ ``transform_action`` / ``reset``) and the episode loop of ``eval/simpler/maniskill2_evaluator.py``
(FALCON-VLA/FALCON d22d7b3). Per control step, in the official order:

1. **Observation.** The third-view RGB frame at the simulator's resolution (512 × 640 Google
   robot, 480 × 640 WidowX), no wrist camera. The VLM sees it resized to the model's square
   (PIL bicubic, aspect not kept); the ESM sees it black-padded to a centred square, then resized
   (``inputs.esm_preprocess == "pad_square"``). Both are made by the policy from the raw frame,
   so the adapter passes the frame unchanged. The instruction is the environment's, stripped and
   put in the prompt ``"<grounding>An image of a robot {instruction}"`` by the policy.
2. **Chunk → action.** Each chunk's gripper logit becomes an open vote ``sigmoid > 0.5``; the last
   5 chunks are averaged uniformly (step t executes ``mean_i chunk_{t-i}[i]``), the arm
   un-normalised (``±0.65`` then ``q01 / q99`` of ``fractal20220817_data`` / ``bridge_orig``,
   folded into the converted checkpoint's statistics; no clipping follows) and the averaged vote
   thresholded at the value the un-normalisation implies (B15: 0.769 with ``norm_action``) —
   the policy does all this with :meth:`SimplerAdapter.execution_config`.
3. **Benchmark action** (this adapter): ``world_vector`` = xyz; ``rot_axangle`` = the
   roll / pitch / yaw deltas as an axis-angle vector (static-axes xyz Euler, transforms3d's
   ``euler2axangle``); ``gripper``: Google robot — the *relative* command ``previous − current``
   of the ±1 open command (0 at the first step of an episode; ±2 on a flip), and a flip is
   repeated for 2 steps ("sticky"); WidowX — +1 (open) only once the policy has said open on
   ≥ 2 consecutive steps, else −1 (so the first step is always −1); ``terminate_episode`` 0.
4. **Reset** at every episode start and whenever the environment's instruction changes (the
   drawer tasks' second sub-task): the ensembling buffer, the policy history and the gripper
   state are cleared.

The official SimplerEnv reset keeps the LSTM head's ESM frame buffer (B13); this adapter clears
every history at a reset (the released SimplerEnv checkpoints have a window of 1, where the two
agree).

CLI (needs SimplerEnv: ``simpler_env``, with ManiSkill2_real2sim and SAPIEN)::

    python -m falcon_jax.policy.adapters.simpler --checkpoint DIR --task google_robot_pick_coke_can
"""

from __future__ import annotations

import math
import sys
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from falcon_jax.data.inputs import ModelInputs
from falcon_jax.policy.adapters import common
from falcon_jax.policy.adapters.common import AdapterError
from falcon_jax.policy.executor import ExecutionConfig

# robot (official ``policy_setup``) → the dataset whose statistics un-normalise its actions
ROBOTS = {"google_robot": "fractal20220817_data", "widowx_bridge": "bridge_orig"}
ENSEMBLE_SIZE = 5  # official ensemble_action: max_len = 5, uniform weights
STICKY_REPEAT = 2  # Google robot: a gripper flip is sent on this many steps
LATE_OPEN = 2  # WidowX: open once the policy said open on this many consecutive steps


def euler_to_axis_angle(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Static-axes xyz Euler angles (R = Rz(yaw)·Ry(pitch)·Rx(roll)) → axis · angle (3,) float64,
    the vector ``axis * angle`` of transforms3d's ``euler2axangle(roll, pitch, yaw)``: the angle
    is 2·atan2(|v|, w) of the rotation's quaternion (w, v), in [0, 2π), with no sign flip."""
    hr, hp, hy = 0.5 * roll, 0.5 * pitch, 0.5 * yaw
    cr, sr, cp, sp, cy, sy = (math.cos(hr), math.sin(hr), math.cos(hp), math.sin(hp),
                              math.cos(hy), math.sin(hy))  # fmt: skip
    # q = q_z(yaw) ⊗ q_y(pitch) ⊗ q_x(roll)
    w = cy * cp * cr + sy * sp * sr
    x = cy * cp * sr - sy * sp * cr
    y = cy * sp * cr + sy * cp * sr
    z = sy * cp * cr - cy * sp * sr
    norm_v = math.sqrt(x * x + y * y + z * z)
    if norm_v == 0.0:
        return np.zeros(3)
    angle = 2.0 * math.atan2(norm_v, w)
    return np.array([x, y, z]) / norm_v * angle


def official_gripper_threshold(statistics: Mapping[str, Any]) -> float:
    """The averaged open vote above which the official wrapper opens, for the checkpoint's
    action statistics (``{"action": {...}}``).

    The official wrapper un-normalises the averaged vote g with the arm's ``norm_action`` bounds
    [m, M] and opens when the result exceeds 0.5, i.e. when g > 2 (0.5 − m) / (M − m) − 1
    (B15: 0.769 for ±0.65). A converted checkpoint carries [m, M] folded into its statistics
    (``convert.vla.official_statistics``: min = q01 + (m + 1)/2 · (q99 − q01)); statistics
    without q01 / q99 beside bounds (a checkpoint trained here) had no ``norm_action`` step: 0.5.
    """
    block = statistics.get("action", statistics)
    if block.get("normalization") != "bounds" or "q01" not in block or "q99" not in block:
        return 0.5
    q01, q99 = np.asarray(block["q01"], np.float64), np.asarray(block["q99"], np.float64)
    lo, hi = np.asarray(block["min"], np.float64), np.asarray(block["max"], np.float64)
    arm = np.asarray(block.get("mask", [True] * 6 + [False]), bool) & (q99 - q01 > 1e-12)
    if not arm.any():
        return 0.5
    a = (lo[arm] - q01[arm]) / (q99[arm] - q01[arm])
    b = (hi[arm] - q01[arm]) / (q99[arm] - q01[arm])
    if np.ptp(a) > 1e-6 or np.ptp(b) > 1e-6:
        raise AdapterError(
            "statistics: min / max are not one affine map of q01 / q99 across the arm dims "
            f"(fractions {np.round(a, 6).tolist()} / {np.round(b, 6).tolist()}): cannot tell "
            "the official norm_action bounds"
        )
    norm_min, norm_max = 2.0 * a.mean() - 1.0, 2.0 * b.mean() - 1.0
    return float(2.0 * (0.5 - norm_min) / (norm_max - norm_min) - 1.0)


class SimplerAdapter:
    """SimplerEnv observation → policy inputs, policy actions → SimplerEnv action.

    Args:
      robot: ``"google_robot"`` or ``"widowx_bridge"`` (the official ``policy_setup``).
      inputs: the checkpoint's ``inputs`` asset.
      dataset: whose statistics the policy un-normalises with (default: the robot's official
        ``unnorm_key`` when the checkpoint has it, else its only dataset).

    ``observation(raw)``: ``raw`` = ``{"image": (H, W, 3) uint8, "instruction": str}`` →
    (``{"image": (1, H, W, 3)}``, instruction). ``action(out)``: the policy's (1, 1, 7) (or
    the server's (1, 7)) → ``{"world_vector" (3,), "rot_axangle" (3,), "gripper" (1,),
    "terminate_episode" (1,), "env_action" (7,)}`` float64 (``env_action`` is what
    ``env.step`` takes).
    """

    def __init__(self, robot: str, inputs: ModelInputs, dataset: str | None = None):
        if robot not in ROBOTS:
            raise AdapterError(f"robot {robot!r}: expected one of {sorted(ROBOTS)}")
        if not isinstance(inputs, ModelInputs):
            raise TypeError(f"inputs: expected a ModelInputs, got {type(inputs).__name__}")
        if tuple(inputs.views) != ("primary",):
            raise AdapterError(
                f"inputs.views is {list(inputs.views)}, but SimplerEnv gives the policy one "
                "third-view camera (['primary'])"
            )
        if inputs.use_depth or inputs.use_camera:
            raise AdapterError(
                "the checkpoint's ESM is conditioned on depth / camera pose "
                f"(use_depth={inputs.use_depth}, use_camera={inputs.use_camera}); the official "
                "SimplerEnv wrapper feeds RGB only"
            )
        if inputs.chunk < ENSEMBLE_SIZE:
            raise AdapterError(
                f"inputs.chunk is {inputs.chunk}: the official SimplerEnv ensemble reads action i "
                f"of the i-th newest of {ENSEMBLE_SIZE} chunks, so the chunk must be ≥ {ENSEMBLE_SIZE}"
            )
        if dataset is None:
            names = sorted(inputs.statistics)
            dataset = ROBOTS[robot] if ROBOTS[robot] in names else None
            if dataset is None and len(names) == 1:
                dataset = names[0]
            if dataset is None:
                raise AdapterError(
                    f"inputs.statistics has datasets {names} and not {ROBOTS[robot]!r}: pass dataset="
                )
        if dataset not in inputs.statistics:
            raise AdapterError(
                f"no statistics for dataset {dataset!r}; inputs.statistics has {sorted(inputs.statistics)}"
            )
        self.robot = robot
        self.inputs = inputs
        self.dataset = dataset
        block = inputs.statistics[dataset].get("action", {})
        # The official wrapper maps the ±1 command through the gripper's q01 / q99 and opens
        # above 0.5 ({0, 1} for the released statistics).
        if "q01" in block and "q99" in block:
            self._gripper_bounds = (float(block["q01"][6]), float(block["q99"][6]))
        else:
            self._gripper_bounds = (0.0, 1.0)
        self.reset()

    # ------------------------------------------------------------------ policy settings

    def execution_config(self) -> ExecutionConfig:
        """How the policy must execute its chunks: ensembling of 5 with the official threshold."""
        return ExecutionConfig(
            mode="ensemble",
            ensemble_size=ENSEMBLE_SIZE,
            gripper_threshold=official_gripper_threshold(self.inputs.statistics[self.dataset]),
        )

    def check_policy(self, policy: Any) -> None:
        """AdapterError when ``policy`` (a FalconPolicy) is not set up as the official wrapper."""
        common.check_execution(policy, self.execution_config(), "SimplerEnv")
        got = getattr(policy, "dataset", self.dataset)
        if got != self.dataset:
            raise AdapterError(
                f"the policy un-normalises with dataset {got!r}, the adapter expects {self.dataset!r}"
            )

    # ------------------------------------------------------------------ episode state

    def reset(self) -> None:
        """A new episode: the next observation starts it (policy memory and gripper state)."""
        self._instruction: str | None = None
        self.new_episode = True
        self._previous_open: float | None = None  # Google robot: last ±1 command
        self._sticky_action = 0.0
        self._sticky_steps = 0
        self._open_streak = 0  # WidowX: consecutive open commands

    def _reset_gripper(self) -> None:
        self._previous_open = None
        self._sticky_action = 0.0
        self._sticky_steps = 0
        self._open_streak = 0

    # ------------------------------------------------------------------ the two maps

    def observation(self, raw: Mapping[str, Any]) -> tuple[dict, str]:
        if not isinstance(raw, Mapping):
            raise AdapterError(f"observation: expected a mapping, got {type(raw).__name__}")
        unknown = sorted(set(raw) - {"image", "instruction"})
        if unknown:
            raise AdapterError(
                f"unknown observation key(s) {unknown}; expected ['image', 'instruction']"
            )
        if "image" not in raw:
            raise AdapterError(f"observation has no 'image'; got keys {sorted(raw)}")
        image = common.check_frame(raw["image"], "observation['image']")
        instruction = common.check_instruction(raw)
        # the evaluator resets the model whenever the environment's instruction changes
        self.new_episode = self._instruction is None or instruction != self._instruction
        if self.new_episode and self._instruction is not None:
            self._reset_gripper()
        self._instruction = instruction
        return {"image": image[None]}, instruction

    def action(self, policy_output: Any) -> dict:
        a = common.action_rows(policy_output, rows=1, where="SimplerAdapter.action")[0]
        lo, hi = self._gripper_bounds
        opened = 0.5 * (a[6] + 1.0) * (hi - lo) + lo > 0.5
        command = 1.0 if opened else -1.0
        if self.robot == "google_robot":
            relative = 0.0 if self._previous_open is None else self._previous_open - command
            self._previous_open = command
            if abs(relative) > 0.5 and self._sticky_steps == 0:
                self._sticky_action = relative
                self._sticky_steps = STICKY_REPEAT
            if self._sticky_steps > 0:
                relative = self._sticky_action
                self._sticky_steps -= 1
            gripper = relative
        else:
            self._open_streak = self._open_streak + 1 if command > 0 else 0
            gripper = 1.0 if self._open_streak >= LATE_OPEN else -1.0
        world = a[:3].copy()
        rot = euler_to_axis_angle(*a[3:6])
        out = {
            "world_vector": world,
            "rot_axangle": rot,
            "gripper": np.array([gripper]),
            "terminate_episode": np.array([0.0]),
        }
        out["env_action"] = np.concatenate([world, rot, out["gripper"]])
        return out


# ----------------------------------------------------------------------------- episode loop


def run_episode(env, agent: common.AdaptedPolicy, get_image, reset_kwargs: Mapping | None = None):
    """One episode in the official evaluator's order (``maniskill2_evaluator.py``): reset the
    env and the agent; until truncation: act on the current frame and instruction, step, take
    the env's (possibly new) instruction — the adapter restarts the policy when it changed —
    and advance a multi-stage task once ``episode_stats["is_drawer_open"]``. Success is the
    last step's ``done``. ``get_image(env, obs)`` → (H, W, 3) uint8; ``reset_kwargs`` go to
    ``env.reset`` (the official scripts pass robot / object placements as ``options``).

    Returns ``{"success", "steps", "episode_stats"}``.
    """
    obs, _ = env.reset(**dict(reset_kwargs or {}))
    instruction = env.get_language_instruction()
    image = get_image(env, obs)
    agent.reset()
    truncated, done, steps, info = False, False, 0, {}
    while not truncated:
        action = agent.step({"image": image, "instruction": instruction})
        obs, _, done, truncated, info = env.step(action["env_action"])
        instruction = env.get_language_instruction()
        if not env.is_final_subtask() and info.get("episode_stats", {}).get(
            "is_drawer_open", False
        ):
            env.advance_to_next_subtask()
        image = get_image(env, obs)
        steps += 1
    return {"success": bool(done), "steps": steps, "episode_stats": info.get("episode_stats", {})}


def robot_of_task(task: str) -> str:
    if task.startswith("google_robot"):
        return "google_robot"
    if task.startswith("widowx"):
        return "widowx_bridge"
    raise AdapterError(
        f"task {task!r}: SimplerEnv task names start with 'google_robot' or 'widowx'"
    )


CLI = common.AdapterCLI(
    module="falcon_jax.policy.adapters.simpler",
    benchmark="SimplerEnv",
    description="Evaluate a FALCON checkpoint in SimplerEnv with the official wrapper's semantics.",
    simulators=("simpler_env", "simpler_env.utils.env.observation_utils"),
    install="SimplerEnv and its ManiSkill2_real2sim fork (github.com/simpler-env/SimplerEnv, "
    "with SAPIEN and a GPU renderer)",
)


def main(argv: Sequence[str] | None = None) -> int:
    parser = CLI.parser()
    parser.add_argument(
        "--task", required=True, help="a simpler_env task, e.g. google_robot_pick_coke_can"
    )
    parser.add_argument("--dataset", default=None, help="statistics to un-normalise with")
    parser.add_argument("--episodes", type=int, default=10)
    args = parser.parse_args(argv)

    robot = robot_of_task(args.task)
    simulators = CLI.import_simulators()  # before any weights are loaded
    if simulators is None:
        return 2
    simpler_env, obs_utils = simulators
    adapter = SimplerAdapter(robot, CLI.checkpoint_inputs(args), args.dataset)
    agent = CLI.agent(adapter, args, dataset=adapter.dataset)
    env = simpler_env.make(args.task)
    results = []
    for episode in range(args.episodes):
        res = run_episode(
            env,
            agent,
            obs_utils.get_image_from_maniskill2_obs_dict,
            {"seed": episode},
        )
        results.append(res)
        print(
            f"episode {episode}: {'success' if res['success'] else 'failure'} ({res['steps']} steps)"
        )
    rate = float(np.mean([r["success"] for r in results])) if results else 0.0
    print(f"{args.task}: success rate {rate:.3f} over {len(results)} episodes")
    CLI.write_results(args, {"task": args.task, "success_rate": rate, "episodes": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())

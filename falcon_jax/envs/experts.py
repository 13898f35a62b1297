"""Scripted experts: closed-loop waypoint controllers for every task family, pure JAX.

Each task family declares its program (``TaskDef.expert``, built from ``programs.py``'s motions): a
short list of phases (move above the object, descend, close, lift, carry, lower, open, retreat,
...). A phase has a TCP target (recomputed every step from the *current*
scene, so the controller corrects for slips), a gripper command, a position tolerance, a minimum
dwell and a time-out. The action is the clipped proportional step towards the target in the
environment's own action units, plus per-episode waypoint offsets, a per-episode speed and small
per-step Gaussian action noise for diversity. The expert restarts its program whenever the
environment's subtask step counter is 0, so it also drives long-horizon chains.

``act`` has no Python control flow on traced values: it vmaps and jits with the environment.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from falcon_jax.envs import env as E
from falcon_jax.envs import programs as P
from falcon_jax.envs import scene as S
from falcon_jax.envs import tasks as T

N_PHASES = P.N_PHASES


@struct.dataclass
class ExpertConfig:
    """Noise knobs. action_noise: std of Gaussian noise on the 6 arm action dims; offset_xy: max
    waypoint offset (m) at grasp and place; speed: (min, max) per-episode proportional gain."""

    action_noise: float = struct.field(pytree_node=False, default=0.05)
    offset_xy: float = struct.field(pytree_node=False, default=0.004)
    speed: tuple[float, float] = struct.field(pytree_node=False, default=(0.75, 1.0))


@struct.dataclass
class ExpertState:
    rng: jax.Array
    phase: jax.Array  # () int32
    phase_steps: jax.Array  # () int32
    grasp_offset: jax.Array  # (2,)
    place_offset: jax.Array  # (2,)
    gain: jax.Array  # ()


def init(rng: jax.Array, config: ExpertConfig = ExpertConfig()) -> ExpertState:
    k1, k2, k3, k4 = jax.random.split(rng, 4)
    o = config.offset_xy
    return ExpertState(
        rng=k4,
        phase=jnp.int32(0),
        phase_steps=jnp.int32(0),
        grasp_offset=jax.random.uniform(k1, (2,), minval=-o, maxval=o),
        place_offset=jax.random.uniform(k2, (2,), minval=-2 * o, maxval=2 * o),
        gain=jax.random.uniform(k3, (), minval=config.speed[0], maxval=config.speed[1]),
    )


def _grasp_yaw(yaw, kind):
    quarter = yaw - (jnp.pi / 2) * jnp.round(yaw / (jnp.pi / 2))
    half = yaw - jnp.pi * jnp.round(yaw / jnp.pi)
    return jnp.where(kind == T.KIND_BRICK, half, quarter)


def context(env: E.TabletopEnv, ex: ExpertState, state: E.State) -> P.ExpertContext:
    """The scene as the expert programs read it (programs.ExpertContext), one world."""
    objects = env.subtask_objects(state)
    _, yaw = env.object_poses(state)
    q = state.data.qpos[env.index.gripper_qpos]
    a = jnp.maximum(state.episode.obj_a, 0)
    pa, ha, bottom_a = objects.pa, objects.ha, objects.bottom_a
    kind_a = state.episode.desc[a] % T.N_KINDS
    is_can = (kind_a == T.KIND_CAN) | (kind_a == T.KIND_BOTTLE)
    zg = jnp.maximum(pa[2] + jnp.where(is_can, 0.2 * ha[2], 0.0), bottom_a + 0.027)
    grasp_xy = pa[:2] + ex.grasp_offset
    return P.ExpertContext(
        **vars(objects),
        ex=ex,
        yaw=yaw,
        q=q,
        cur_yaw=q[3],
        zg=zg,
        hang=zg - bottom_a,  # TCP height above the object's bottom while it is held
        gyaw=_grasp_yaw(yaw[a], kind_a),
        grasp_xy=grasp_xy,
        grasp=jnp.concatenate([grasp_xy, zg[None]]),
        above_a=jnp.concatenate([grasp_xy, (pa[2] + ha[2] + 0.06)[None]]),
        handle=jnp.array(S.DRAWER_HANDLE) - jnp.array([objects.drawer_opening, 0.0, 0.0]),
    )


def _programs(env: E.TabletopEnv, ex: ExpertState, state: E.State):
    """Every registered family's program (registry order), stacked, then the active task's."""
    ctx = context(env, ex, state)
    progs = [t.expert(ctx).finish() for t in env.registry.tasks]
    stacked = [jnp.stack([p[i] for p in progs]) for i in range(6)]
    return tuple(x[state.episode.task] for x in stacked), ctx.tcp, ctx.q


def act(
    env: E.TabletopEnv, ex: ExpertState, state: E.State, config: ExpertConfig = ExpertConfig()
) -> tuple[jax.Array, ExpertState]:
    """The expert's (7,) action for one world and its updated state."""
    restart = state.info["step"] == 0
    phase = jnp.where(restart, 0, ex.phase)
    phase_steps = jnp.where(restart, 0, ex.phase_steps)
    (target, yaw_t, grip, tol, hold, max_steps), tcp, q = _programs(env, ex, state)
    # Advance through every phase that is already complete (at most one per step).
    err = jnp.linalg.norm(target[phase] - tcp)
    yaw_err = jnp.abs(E._wrap(yaw_t[phase] - q[3]))
    done = (((err < tol[phase]) & (yaw_err < 0.08)) & (phase_steps >= hold[phase])) | (
        phase_steps >= max_steps[phase]
    )
    phase = jnp.where(done, jnp.minimum(phase + 1, N_PHASES - 1), phase)
    phase_steps = jnp.where(done, 0, phase_steps + 1)
    delta = (target[phase] - tcp) / E.POS_SCALE * ex.gain
    # Saturate by the largest axis so the direction of motion is kept.
    delta = delta / jnp.maximum(1.0, jnp.max(jnp.abs(delta)))
    rot = jnp.stack([-q[5], -q[4], E._wrap(yaw_t[phase] - q[3])]) / E.ROT_SCALE
    rot = jnp.clip(rot, -1.0, 1.0)
    rng, k = jax.random.split(ex.rng)
    noise = config.action_noise * jax.random.normal(k, (6,))
    arm = jnp.clip(jnp.concatenate([delta, rot]) + noise, -1.0, 1.0)
    action = jnp.concatenate([arm, grip[phase][None]])
    return action, ex.replace(rng=rng, phase=phase, phase_steps=phase_steps)


def rollout(
    env: E.TabletopEnv,
    rng: jax.Array,
    task,
    variation,
    n_steps: int,
    config: ExpertConfig = ExpertConfig(),
    keep_obs: bool = True,
):
    """Runs the expert for ``n_steps`` from a fresh reset of one world (vmap for batches).

    Returns (first State, per-step dict of stacked arrays: ``obs`` (if keep_obs), ``action``,
    ``done``, ``success``, ``reward``, ``error``, and the final State).
    """
    k_env, k_ex = jax.random.split(rng)
    state0 = env.reset(k_env, task, variation)
    ex0 = init(k_ex, config)

    def body(carry, _):
        state, ex = carry
        action, ex = act(env, ex, state, config)
        nxt = env.step(state, action)
        out = {
            "action": action,
            "done": nxt.done,
            "success": nxt.info["success"],
            "reward": nxt.reward,
            "error": nxt.info["error"],
        }
        if keep_obs:
            out["obs"] = state.obs
        return (nxt, ex), out

    (final, _), traj = jax.lax.scan(body, (state0, ex0), None, length=n_steps)
    return state0, traj, final

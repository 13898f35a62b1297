"""Long-horizon chains: the candidate table and the feasibility-aware chain sampler.

Every chainable family (``TaskDef.chain``, a ``registry.ChainRule``) offers argument rows over
the chain scene's objects (:data:`CHAIN_OBJECTS`) and says, on an abstract scene state
(:class:`ChainView`), which rows are feasible and how the state changes once the subtask is done.
:func:`sample_chain` rolls that abstract state forward for ``CHAIN_LEN`` steps, each step drawing
uniformly among the feasible rows and never repeating the previous task family.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from falcon_jax.envs import scene as S

CHAIN_LEN = 5
N_OBJ = S.N_BLOCKS + S.N_CANS


@dataclasses.dataclass(frozen=True)
class ChainObjects:
    """Slots a chain may use: ``blocks`` (box slots), ``objects`` (blocks + cans), cloths."""

    blocks: tuple[int, ...]
    objects: tuple[int, ...]
    n_plates: int


# The chain scene (TabletopEnv.reset_chain): box slots 0–2, can slot 0 and both cloths.
CHAIN_OBJECTS = ChainObjects(blocks=(0, 1, 2), objects=(0, 1, 2, S.N_BLOCKS), n_plates=S.N_PLATES)


# --- argument-row generators for ChainRule.args ---------------------------------------------------
def no_args(o: ChainObjects):
    return [(-1, -1, -1)]


def each_object(o: ChainObjects):
    return [(x, -1, -1) for x in o.objects]


def each_block(o: ChainObjects):
    return [(x, -1, -1) for x in o.blocks]


def object_on_cloth(o: ChainObjects):
    return [(x, -1, p) for x in o.objects for p in range(o.n_plates)]


def block_pairs(o: ChainObjects):
    return [(x, y, -1) for x in o.blocks for y in o.blocks if x != y]


def object_pairs(o: ChainObjects):
    return [(x, y, -1) for x in o.objects for y in o.objects if x != y]


@dataclasses.dataclass(frozen=True)
class ChainView:
    """The abstract scene at one chain step, over the K candidate rows (what ChainRule.feasible
    reads). oa / ob / pl (K,): the rows' A, B, cloth (-1: none); fa / fb (K,): A / B is still free
    (True where the row has none). free (N_OBJ,), plate_free (N_PLATES,), xy (N_OBJ, 2),
    drawer_open (), light (): the abstract state."""

    oa: jax.Array
    ob: jax.Array
    pl: jax.Array
    fa: jax.Array
    fb: jax.Array
    free: jax.Array
    plate_free: jax.Array
    xy: jax.Array
    drawer_open: jax.Array
    light: jax.Array

    @property
    def cloth_free(self) -> jax.Array:
        return self.plate_free[jnp.maximum(self.pl, 0)]

    @property
    def far_ab(self) -> jax.Array:
        """(K,) A and B more than 17 cm apart."""
        a, b = jnp.maximum(self.oa, 0), jnp.maximum(self.ob, 0)
        return jnp.linalg.norm(self.xy[a] - self.xy[b], axis=-1) > 0.17

    def corridor_clear(self, sign: float) -> jax.Array:
        """(K,) no other free object within 9 cm in x and 22 cm along a push of A along sign·y,
        and A far enough from the workspace edge."""
        a = jnp.maximum(self.oa, 0)
        xy, free = self.xy, self.free
        rel = xy[None, :, :] - xy[a][:, None, :]  # (K, N_OBJ, 2)
        block = (
            (jnp.abs(rel[..., 0]) < 0.09)
            & (rel[..., 1] * sign > -0.02)
            & (rel[..., 1] * sign < 0.22)
            & free[None]
            & (jnp.arange(N_OBJ)[None] != a[:, None])
        )
        in_ws = xy[a, 1] * sign < S.WORK_Y[1] - 0.13
        return ~jnp.any(block, axis=1) & in_ws


@dataclasses.dataclass(frozen=True)
class ChainMove:
    """What ChainRule.moves_a reads: xy_a, xy_b (2,) of the row's A and B, plate_xy (2,) of its
    cloth (slot / cloth 0's where the row has none)."""

    xy_a: jax.Array
    xy_b: jax.Array
    plate_xy: jax.Array


# The row of a chain step at which no sub-task of the allowed families was feasible.
NO_FEASIBLE_ROW = (-1, -1, -1, -1)


def sample_chain(registry, rng, free, plate_free, xy, plate_xy, drawer_open, light, families=None):
    """(CHAIN_LEN, 4) int32 rows (task, obj_a, obj_b, plate) feasible in sequence (jittable).

    free (N_OBJ,) / plate_free (N_PLATES,): objects / cloths on the table and not yet used; xy
    (N_OBJ, 2), plate_xy (N_PLATES, 2): positions; drawer_open, light (): the start state.
    families: the family names sub-tasks are drawn from (static; ``None``: every chainable one,
    ``Registry.chain_family_mask``). A step where none of them is feasible gets
    :data:`NO_FEASIBLE_ROW` (and so does every later step), which evaluators refuse.
    """
    allowed = jnp.asarray(registry.chain_family_mask(families))
    cand = jnp.asarray(registry.chain_candidates(CHAIN_OBJECTS))
    chainable = [i for i, t in enumerate(registry.tasks) if t.chain is not None]
    rules = {i: registry.tasks[i].chain for i in chainable}

    # Per-task effect tables, indexed by the sampled (traced) task id (inert for families outside
    # chains: they are never sampled).
    def effect(field, fn):
        return jnp.asarray(
            np.array([t.chain is not None and fn(getattr(t.chain, field)) for t in registry.tasks])
        )

    has_drawer = effect("drawer_after", lambda v: v is not None)
    drawer_to = effect("drawer_after", bool)
    has_light = effect("light_after", lambda v: v is not None)
    light_to = effect("light_after", bool)
    consumes_a = effect("consumes_a", bool)
    consumes_b = effect("consumes_b", bool)
    consumes_cloth = effect("consumes_cloth", bool)
    movers = [i for i in chainable if rules[i].moves_a is not None]

    keys = jax.random.split(rng, CHAIN_LEN)
    rows = []
    prev_task = jnp.int32(-1)
    valid = jnp.bool_(True)
    for i in range(CHAIN_LEN):
        t, oa, ob, pl = cand[:, 0], cand[:, 1], cand[:, 2], cand[:, 3]
        view = ChainView(
            oa=oa,
            ob=ob,
            pl=pl,
            fa=free[jnp.maximum(oa, 0)] | (oa < 0),
            fb=free[jnp.maximum(ob, 0)] | (ob < 0),
            free=free,
            plate_free=plate_free,
            xy=xy,
            drawer_open=drawer_open,
            light=light,
        )
        feasible = jnp.select(
            [t == k for k in chainable], [rules[k].feasible(view) for k in chainable], False
        )
        feasible &= (t != prev_task) & allowed[t]
        logits = jnp.where(feasible, 0.0, -jnp.inf)
        k = jax.random.categorical(keys[i], logits)
        valid = valid & feasible.any()
        row = jnp.where(valid, cand[k], jnp.asarray(NO_FEASIBLE_ROW, cand.dtype))
        rows.append(row)
        ti, ai, bi, pi = (
            row[0],
            jnp.maximum(row[1], 0),
            jnp.maximum(row[2], 0),
            jnp.maximum(row[3], 0),
        )
        prev_task = ti
        drawer_open = jnp.where(has_drawer[ti], drawer_to[ti], drawer_open)
        light = jnp.where(has_light[ti], light_to[ti], light)
        free = free.at[ai].set(jnp.where(consumes_a[ti] & (row[1] >= 0), False, free[ai]))
        free = free.at[bi].set(jnp.where(consumes_b[ti] & (row[2] >= 0), False, free[bi]))
        plate_free = plate_free.at[pi].set(jnp.where(consumes_cloth[ti], False, plate_free[pi]))
        move = ChainMove(xy_a=xy[ai], xy_b=xy[bi], plate_xy=plate_xy[pi])
        new_a = jnp.select(
            [ti == m for m in movers], [rules[m].moves_a(move) for m in movers], xy[ai]
        )
        xy = xy.at[ai].set(jnp.where(row[1] >= 0, new_a, xy[ai]))
    return jnp.stack(rows)

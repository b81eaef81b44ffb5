"""gymnax-style functional environments over the EvoGym simulator; the body is data in `params`."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from misco_jax.envs import observations as ob
from misco_jax.envs.spaces import box
from misco_jax.keys import raw_key
from misco_jax.envs.tasks import INSTABILITY_PENALTY, Snapshot, TaskSpec, catcher_layout, get_task
from misco_jax.sim.numerics import mul, with_x64
from misco_jax.sim import PHYSICS, fast, physics
from misco_jax.sim.physics import SimState
from misco_jax.sim.lattice import LatticeTables, lattice_body, lattice_tables
from misco_jax.sim.scene import Capacity, SimBody, Terrain, build_terrain, compile_body_arrays

ACTION_LOW, ACTION_HIGH = 0.6, 1.6
PRECISIONS = {"float64": jnp.float64, "float32": jnp.float32}


@struct.dataclass
class EnvParams:
    """Everything that varies without recompiling: the body (batched with vmap) and the world."""

    body: SimBody
    terrain: Terrain


@struct.dataclass
class EnvState:
    sim: SimState
    step: jnp.ndarray  # () int32 env steps taken in this episode
    layout: jnp.ndarray  # () int32 world layout (Catcher's random offsets)
    memo: object  # the task's own state: Flipper's flip counter, BidirectionalWalker's goals, else () int32
    overflow: jnp.ndarray  # () bool, sticky: a contact buffer overflowed this episode


@dataclasses.dataclass(frozen=True)
class Env:
    """One EvoGym task at a fixed capacity and precision. Hashable, so it can be a static argument.

    Observations are padded to `obs_size`: [head, x of P points, y of P points, tail] with P the point
    capacity; `obs_mask(params)` marks the real entries, which in order are EvoGym's observation.
    Actions are padded to `action_size` (one slot per cell of the capacity box); `action_mask`.
    `physics` picks the kernel: "fast" (the default) or "exact" (EvoGym's float64 bits, for parity).

    Every public method runs with JAX's 64-bit types on (`with_x64`), in either precision, so an env
    computes the same whether or not the caller enabled x64 (and indices and random draws do not
    change with it); a float32 env still keeps its state in float32."""

    task_name: str = "Walker-v0"
    capacity: Capacity = Capacity()
    precision: str = "float64"
    physics: str = "fast"

    def __post_init__(self):
        get_task(self.task_name)
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {sorted(PRECISIONS)}, got {self.precision!r}")
        if self.physics not in PHYSICS:
            raise ValueError(f"physics must be one of {sorted(PHYSICS)}, got {self.physics!r}")

    # ----------------------------------------------------------------- static description
    @property
    def task(self) -> TaskSpec:
        return get_task(self.task_name)

    @property
    def dtype(self):
        return PRECISIONS[self.precision]

    @property
    def max_steps(self) -> int:
        return self.task.max_steps

    @property
    def robot_points(self) -> int:
        return self.capacity.points

    @property
    def obs_size(self) -> int:
        return self.task.head_size + 2 * self.robot_points + self.task.tail_size

    @property
    def action_size(self) -> int:
        return self.capacity.cells

    @functools.cached_property
    def world(self):
        return self.task.world()

    @functools.cached_property
    def terrain(self) -> Terrain:
        return build_terrain(self.world, self.capacity)

    @functools.cached_property
    def lattice(self) -> LatticeTables:
        """The fast physics' constant tables for this task and capacity."""
        return lattice_tables(self.world, self.capacity)

    def _body(self, body, start=None) -> SimBody:
        arrays = compile_body_arrays(body, self.world, self.capacity, start)
        return SimBody(**arrays, lattice=lattice_body(body, self.lattice, arrays))

    # ----------------------------------------------------------------- host-side construction
    def _cast(self, tree):
        def cast(x):
            x = jnp.asarray(x)
            return x.astype(self.dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x

        return jax.tree.map(cast, tree)

    @with_x64
    def make_params(self, body, start=None) -> EnvParams:
        """Params for one body (validated; ValueError names the problem). `start` overrides (x, y)."""
        return EnvParams(body=self._cast(self._body(body, start)), terrain=self._cast(self.terrain))

    @with_x64
    def make_batch_params(self, bodies) -> EnvParams:
        """Params for a list of bodies: body fields get a leading batch axis, the terrain does not."""
        if not len(bodies):
            raise ValueError("make_batch_params needs at least one body")
        stacked = jax.tree.map(lambda *xs: np.stack(xs), *[self._body(b) for b in bodies])
        return EnvParams(body=self._cast(stacked), terrain=self._cast(self.terrain))

    @staticmethod
    def batch_axes() -> EnvParams:
        """`in_axes` for vmapping over params from `make_batch_params`."""
        return EnvParams(body=0, terrain=None)

    @with_x64
    def obs_mask(self, params: EnvParams) -> jnp.ndarray:
        head, tail = self.task.head_size, self.task.tail_size
        pts = jnp.arange(self.robot_points) < params.body.n_robot_points
        return jnp.concatenate([jnp.ones(head, bool), pts, pts, jnp.ones(tail, bool)])

    def observation_space(self, params: EnvParams | None = None):
        """gymnax `spaces.Box(-100, 100, (obs_size,))` of the padded observation (EvoGym's bounds; not
        clipped, as in EvoGym); `obs_mask(params)` marks the real entries."""
        return box(-100.0, 100.0, (self.obs_size,), self.dtype)

    def action_space(self, params: EnvParams | None = None):
        """gymnax `spaces.Box(0.6, 1.6, (action_size,))` of the padded action; `action_mask(params)`
        marks the body's actuators (the other slots are ignored)."""
        return box(ACTION_LOW, ACTION_HIGH, (self.action_size,), self.dtype)

    def action_mask(self, params: EnvParams) -> jnp.ndarray:
        return params.body.actuator_mask

    def pad_action(self, action, params: EnvParams) -> np.ndarray:
        """Host-side: check an unpadded EvoGym action against the body and pad it."""
        a = np.asarray(action, dtype=np.float64)
        n = int(params.body.n_actuators)
        if a.ndim != 1 or a.shape[0] != n:
            raise ValueError(
                f"action must be a vector of length {n} (one entry per actuator of this body), got shape {a.shape}"
            )
        out = np.ones(self.action_size)
        out[:n] = a
        return out

    # ----------------------------------------------------------------- pure functions
    def _snapshot(self, sim: SimState, params: EnvParams, layout) -> Snapshot:
        body, task = params.body, self.task
        pr = self.robot_points
        mask = body.point_mask[:pr]
        rpos, rvel = sim.pos[:pr], sim.vel[:pr]
        robot_com_vox = ob.com_voxels(rpos, mask)
        robot_com = mul(robot_com_vox, 0.1)  # guarded: rewards subtract two of these (sim.numerics)
        robot_ort = ob.orientation(rpos, body.robot_init, mask) if task.robot_orientation else None
        pkg_com = pkg_vcom = pkg_ort = floor = None
        if task.has_package:
            ppos, pvel = sim.pos[pr:], sim.vel[pr:]
            pmask = body.point_mask[pr:]
            pkg_com, pkg_vcom = ob.com(ppos, pmask), ob.com(pvel, pmask)
            if task.package_orientation:
                ref = params.terrain.dynamic_init[layout].astype(ppos.dtype)
                pkg_ort = ob.orientation(ppos, ref, pmask)
        ceiling = area = extents = None
        if task.floor_reach or task.ceiling_reach:
            # every non-robot point where it is now: the static objects' from the terrain, the moving
            # objects' (soft terrain, blocks) from the state (docs/evogym.md#physics-the-further-tasks-need)
            terrain = params.terrain
            still = jnp.where(terrain.static_points[:, None], terrain.points[layout].astype(rpos.dtype), jnp.nan)
            seen = jnp.concatenate([still, sim.pos[pr:]])
            if task.floor_reach:
                floor = ob.floor_sensor(robot_com_vox, seen, task.floor_reach)
            if task.ceiling_reach:
                ceiling = ob.ceiling_sensor(robot_com_vox, seen, task.ceiling_reach)
        if task.shape_metrics:
            seen = ob.readback(rpos)
            area, extents = ob.hull_area(seen, mask), ob.extents(seen, mask)
        return Snapshot(
            robot_com,
            ob.com(rvel, mask),
            robot_ort,
            pkg_com,
            pkg_vcom,
            pkg_ort,
            floor,
            robot_com_vox,
            ceiling,
            area,
            extents,
        )

    def _observe(self, snap: Snapshot, sim: SimState, params: EnvParams) -> jnp.ndarray:
        pr = self.robot_points
        mask = params.body.point_mask[:pr]
        rx, ry = ob.relative_positions(sim.pos[:pr], mask, snap.robot_com_voxels)
        parts = self.task.head(snap) + [rx, ry] + self.task.tail(snap)
        return jnp.concatenate([jnp.atleast_1d(p) for p in parts]).astype(self.dtype)

    def _initial_state(self, layout, params: EnvParams, key=None, goals=None) -> EnvState:
        init = params.body.robot_init
        dyn = params.terrain.dynamic_init[layout].astype(init.dtype)
        pos = jnp.concatenate([init, dyn])
        zeros = jnp.zeros_like(pos)
        memo = self.task.init_memo(jax.random.PRNGKey(0) if key is None else key, goals)
        return EnvState(
            sim=SimState(pos, zeros, zeros),
            step=jnp.int32(0),
            layout=jnp.int32(layout),
            memo=memo,
            overflow=jnp.array(False),
        )

    @with_x64
    def draw_layout(self, key) -> jnp.ndarray:
        """Catcher's random offsets (dx in -6..4, then dy in 0..5) from the key; 0 for other tasks."""
        key = raw_key(key)
        n = self.terrain.layout_offsets.shape[0]
        if n == 1:
            return jnp.int32(0)
        kx, ky = jax.random.split(key)
        # int32 draws: 64-bit random bits, traced here under x64, would not lower in a caller's jit with x64 off
        ox = jax.random.randint(kx, (), -6, 5, jnp.int32)
        oy = jax.random.randint(ky, (), 0, 6, jnp.int32)
        return (ox + 6) * 6 + oy

    @with_x64
    def reset_to_layout(self, layout, params: EnvParams, key=None, goals=None):
        """(obs, state) at the start of an episode in a given layout. BidirectionalWalker-v0 draws its
        goals from `key` (a fixed key where None), unless `goals` lists them (voxel x positions)."""
        key = None if key is None else raw_key(key)
        state = self._initial_state(layout, params, key, goals)
        snap = dataclasses.replace(self._snapshot(state.sim, params, layout), memo=state.memo)
        return self._observe(snap, state.sim, params), state

    @with_x64
    def reset(self, key, params: EnvParams):
        """(obs, state) at the start of an episode. Catcher's layout and BidirectionalWalker's goals are
        drawn from `key` (typed or legacy)."""
        key = raw_key(key)
        return self.reset_to_layout(self.draw_layout(key), params, jax.random.fold_in(key, 1))

    @with_x64
    def step_no_reset(self, state: EnvState, action, params: EnvParams):
        """One env step without auto-reset: (obs, state, reward, terminated, info).

        Non-finite actions: NaN becomes 1.0 (the rest length), +-inf clips to 1.6 / 0.6, and
        info['nonfinite_action'] is set, so no NaN ever reaches the state."""
        action = jnp.asarray(action, self.dtype)
        if action.shape != (self.action_size,):  # a wrong shape would otherwise broadcast or fail deep in JAX
            raise ValueError(
                f"{self.task_name}: action must have shape (env.action_size,) = ({self.action_size},) "
                f"(one slot per cell of the capacity; env.action_mask(params) marks the actuators), "
                f"got {action.shape}; batch with jax.vmap"
            )
        nonfinite = jnp.any(~jnp.isfinite(action) & params.body.actuator_mask)
        action = jnp.clip(jnp.where(jnp.isnan(action), 1.0, action), ACTION_LOW, ACTION_HIGH)
        pre = self._snapshot(state.sim, params, state.layout)
        if self.physics == "fast":
            sim, aborted, overflow = fast.env_substeps(
                state.sim, action, params.body, params.terrain, state.layout, self.lattice, self.capacity
            )
        else:
            sim, aborted, overflow = physics.env_substeps(
                state.sim, action, params.body, params.terrain, state.layout, self.capacity
            )
        post = dataclasses.replace(self._snapshot(sim, params, state.layout), memo=state.memo)
        reward, terminated, memo = self.task.reward(pre, post, state.memo)
        reward = reward + jnp.where(aborted, INSTABILITY_PENALTY, 0.0)
        terminated = terminated | aborted
        obs = self._observe(post, sim, params)
        new_state = EnvState(
            sim=sim, step=state.step + 1, layout=state.layout, memo=memo, overflow=state.overflow | overflow
        )
        info = {"unstable": aborted, "contact_overflow": new_state.overflow, "nonfinite_action": nonfinite}
        return obs, new_state, reward.astype(self.dtype), terminated, info

    @with_x64
    def step(self, key, state: EnvState, action, params: EnvParams):
        """gymnax-style step with auto-reset: (obs, state, reward, terminated, truncated, info).

        `truncated` is the time limit (EvoGym's max_episode_steps), kept apart from `terminated`.
        When the episode ends, obs and state are those of a fresh episode (layout drawn from key);
        the last observation of the finished episode is info['final_observation'] (gymnax 1.0's name)."""
        obs, new_state, reward, terminated, info = self.step_no_reset(state, action, params)
        truncated = (new_state.step >= self.max_steps) & ~terminated
        done = terminated | truncated
        reset_obs, reset_state = self.reset(key, params)
        state_out = jax.tree.map(lambda r, s: jnp.where(done, r, s), reset_state, new_state)
        obs_out = jnp.where(done, reset_obs, obs)
        info = dict(info, final_observation=obs)
        return obs_out, state_out, reward, terminated, truncated, info


def make(task: str, capacity: Capacity | None = None, precision: str = "float64", physics: str = "fast") -> Env:
    """An environment for an EvoGym task name (e.g. 'Walker-v0'); the capacity defaults to `Capacity()`
    (a 5x5 body) for every task, the physics to "fast" ("exact" for EvoGym's bits)."""
    return Env(task, capacity or Capacity(), precision, physics)


def layout_for_offset(env: Env, offset) -> int:
    if env.terrain.layout_offsets.shape[0] == 1:
        raise ValueError(f"{env.task_name} has no package offset (only Catcher-v0 does)")
    return catcher_layout(offset)

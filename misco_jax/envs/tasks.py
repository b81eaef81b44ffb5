"""The nine EvoGym tasks: worlds, observation layouts, rewards and terminations (model §7)."""
from __future__ import annotations

import dataclasses
import functools
import itertools
from typing import Callable

import jax.numpy as jnp
import numpy as np

from misco_jax.envs import observations as ob
from misco_jax.sim.numerics import mul
from misco_jax.sim.scene import WorldSpec
from misco_jax.sim.world import load_object, load_world, placed, sort_objects

INSTABILITY_PENALTY = -3.0


@dataclasses.dataclass(frozen=True)
class Snapshot:
    """What the task layer reads from one simulator snapshot."""

    robot_com: jnp.ndarray
    robot_vcom: jnp.ndarray
    robot_ort: jnp.ndarray | None
    pkg_com: jnp.ndarray | None
    pkg_vcom: jnp.ndarray | None
    pkg_ort: jnp.ndarray | None
    floor: jnp.ndarray | None
    robot_com_voxels: jnp.ndarray


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    name: str
    world: Callable[[], WorldSpec]
    max_steps: int
    head: Callable[[Snapshot], list]  # observation parts before the relative positions
    tail: Callable[[Snapshot], list]  # parts after them
    head_size: int
    tail_size: int
    reward: Callable  # (pre, post, flips) -> (reward, terminated, flips)
    robot_orientation: bool = False
    package_orientation: bool = False
    floor_reach: int = 0

    @property
    def has_package(self) -> bool:
        return bool(self.world().dynamic_objects)


def _file_world(file: str, start: tuple[int, int]) -> Callable[[], WorldSpec]:
    @functools.cache
    def build() -> WorldSpec:
        _, objs = load_world(file)
        return WorldSpec(robot_start=start, layouts=(tuple(sort_objects(objs)),))
    return build


CATCHER_X = tuple(range(-6, 5))
CATCHER_Y = tuple(range(0, 6))


@functools.cache
def _catcher_world() -> WorldSpec:
    _, ground = load_world("Walker-v0")
    pkg, peg = load_object("package"), load_object("peg")
    layouts, offsets = [], []
    for ox, oy in itertools.product(CATCHER_X, CATCHER_Y):
        objs = list(ground) + [placed(pkg, "package", 21 + ox, 41 + oy), placed(peg, "peg1", 17 + ox, 39 + oy),
                               placed(peg, "peg2", 19 + ox, 25 + oy)]
        layouts.append(tuple(sort_objects(objs)))
        offsets.append((ox, oy))
    return WorldSpec(robot_start=(22, 1), layouts=tuple(layouts), layout_offsets=tuple(offsets))


def catcher_layout(offset) -> int:
    """Index of Catcher's layout for the voxel offset (dx, dy), dx in -6..4, dy in 0..5."""
    ox, oy = int(offset[0]), int(offset[1])
    if ox not in CATCHER_X or oy not in CATCHER_Y:
        raise ValueError(f"Catcher-v0 package_offset must have dx in -6..4 and dy in 0..5, got {(ox, oy)}")
    return CATCHER_X.index(ox) * len(CATCHER_Y) + CATCHER_Y.index(oy)


def _dx(pre: Snapshot, post: Snapshot, i: int = 0):
    return post.robot_com[i] - pre.robot_com[i]


def _finish_line(reward, post, flips):
    """Walker, Carrier and Pusher: +1 and terminated once the robot's COM passes x = 99 voxels."""
    done = post.robot_com[0] > 99 * 0.1
    return reward + jnp.where(done, 1.0, 0.0), done, flips


def _walker(pre, post, flips):
    return _finish_line(_dx(pre, post), post, flips)


def _climber(pre, post, flips):
    r = _dx(pre, post, 1)
    done = post.robot_com[1] > 86 * 0.1
    return r + jnp.where(done, 1.0, 0.0), done, flips


def _downstepper(pre, post, flips):
    r = _dx(pre, post)
    goal = post.robot_com[0] > 74 * 0.1
    flipped = ob.upright_violation(post.robot_ort)
    r = r + jnp.where(goal, 2.0, 0.0) + jnp.where(flipped, -3.0, 0.0)
    return r, goal | flipped, flips


def _carrier(pre, post, flips):
    r = 0.5 * (post.pkg_com[0] - pre.pkg_com[0]) + 0.5 * _dx(pre, post)
    r = r + jnp.where(post.pkg_com[1] < 3.0 * 0.1, mul(10.0, post.pkg_com[1] - pre.pkg_com[1]), 0.0)
    return _finish_line(r, post, flips)


def _pusher(pre, post, flips):
    gap_pre = jnp.abs(pre.robot_com[0] - pre.pkg_com[0])
    gap_post = jnp.abs(post.robot_com[0] - post.pkg_com[0])
    r = mul(0.75, post.pkg_com[0] - pre.pkg_com[0]) + 0.5 * _dx(pre, post) + (gap_pre - gap_post)
    r = r + jnp.where(post.pkg_com[1] < 0.0, mul(10.0, post.pkg_com[1] - pre.pkg_com[1]), 0.0)
    return _finish_line(r, post, flips)


def _catcher(pre, post, flips):
    gap_pre = jnp.abs(pre.robot_com[0] - pre.pkg_com[0])
    gap_post = jnp.abs(post.robot_com[0] - post.pkg_com[0])
    r = gap_pre - gap_post
    r = r + jnp.where(post.pkg_com[1] < 5.0 * 0.1, mul(10.0, post.pkg_com[1] - pre.pkg_com[1]), 0.0)
    return r, jnp.array(False), flips


def _platformjumper(pre, post, flips):
    r = _dx(pre, post)
    fell = post.robot_com[1] < 4 * 0.1
    flipped = ob.upright_violation(post.robot_ort)
    r = r + jnp.where(fell, -3.0, 0.0) + jnp.where(flipped, -3.0, 0.0)
    return r, fell | flipped, flips


def _flipper(pre, post, flips):
    o1, o2 = pre.robot_ort, post.robot_ort
    f1 = mul(2 * np.pi, flips.astype(o1.dtype)) + o1
    flips = flips - jnp.where((o1 < np.pi / 3) & (o2 > 5 * np.pi / 3), 1, 0)
    flips = flips + jnp.where((o1 > 5 * np.pi / 3) & (o2 < np.pi / 3), 1, 0)
    f2 = mul(2 * np.pi, flips.astype(o2.dtype)) + o2
    return f2 - f1, post.robot_com[0] < 0.1, flips


def _jumper(pre, post, flips):
    r = mul(10.0, _dx(pre, post, 1)) - mul(5.0, jnp.abs(_dx(pre, post)))
    return r, jnp.array(False), flips


TASKS: dict[str, TaskSpec] = {
    "Walker-v0": TaskSpec("Walker-v0", _file_world("Walker-v0", (1, 1)), 500,
                          lambda s: [s.robot_vcom], lambda s: [], 2, 0, _walker),
    "Climber-v0": TaskSpec("Climber-v0", _file_world("Climber-v0", (1, 1)), 400,
                           lambda s: [s.robot_vcom], lambda s: [], 2, 0, _climber),
    "DownStepper-v0": TaskSpec("DownStepper-v0", _file_world("DownStepper-v0", (1, 11)), 500,
                               lambda s: [s.robot_vcom, s.robot_ort[None]], lambda s: [s.floor], 3, 11,
                               _downstepper, robot_orientation=True, floor_reach=5),
    "Carrier-v0": TaskSpec("Carrier-v0", _file_world("Carrier-v0", (1, 1)), 500,
                           lambda s: [s.robot_vcom, s.pkg_com - s.robot_com, s.pkg_vcom], lambda s: [], 6, 0,
                           _carrier),
    "Pusher-v0": TaskSpec("Pusher-v0", _file_world("Pusher-v0", (1, 1)), 500,
                          lambda s: [s.robot_vcom, s.pkg_com - s.robot_com, s.pkg_vcom], lambda s: [], 6, 0,
                          _pusher),
    "Catcher-v0": TaskSpec("Catcher-v0", _catcher_world, 400,
                           lambda s: [s.pkg_com - s.robot_com, s.robot_vcom, s.pkg_vcom, s.pkg_ort[None]],
                           lambda s: [], 7, 0, _catcher, package_orientation=True),
    "PlatformJumper-v0": TaskSpec("PlatformJumper-v0", _file_world("PlatformJumper-v0", (1, 6)), 1000,
                                  lambda s: [s.robot_vcom, s.robot_ort[None]], lambda s: [s.floor], 3, 11,
                                  _platformjumper, robot_orientation=True, floor_reach=5),
    "Flipper-v0": TaskSpec("Flipper-v0", _file_world("Flipper-v0", (60, 1)), 600,
                           lambda s: [s.robot_ort[None]], lambda s: [], 1, 0, _flipper, robot_orientation=True),
    "Jumper-v0": TaskSpec("Jumper-v0", _file_world("Jumper-v0", (32, 1)), 500,
                          lambda s: [s.robot_vcom], lambda s: [s.floor], 2, 5, _jumper, floor_reach=2),
}


def get_task(name: str) -> TaskSpec:
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(TASKS)}")
    return TASKS[name]

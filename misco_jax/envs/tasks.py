"""EvoGym's tasks: worlds, observation layouts, rewards and terminations (docs/evogym.md#tasks)."""

from __future__ import annotations

import dataclasses
import functools
import itertools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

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
    ceiling: jnp.ndarray | None = None
    hull_area: jnp.ndarray | None = None  # convex-hull area of the robot's points (shape tasks)
    extents: jnp.ndarray | None = None  # (width, height) of the robot's points (shape tasks)
    memo: object = None  # the task's own state as the observation shows it (before this step's update)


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
    ceiling_reach: int = 0
    shape_metrics: bool = False
    # the task's own state (EnvState.memo): Flipper's flip counter by default, BidirectionalWalker's goals
    init_memo: Callable = lambda key, goals=None: jnp.int32(0)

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
        objs = list(ground) + [
            placed(pkg, "package", 21 + ox, 41 + oy),
            placed(peg, "peg1", 17 + ox, 39 + oy),
            placed(peg, "peg2", 19 + ox, 25 + oy),
        ]
        layouts.append(tuple(sort_objects(objs)))
        offsets.append((ox, oy))
    return WorldSpec(robot_start=(22, 1), layouts=tuple(layouts), layout_offsets=tuple(offsets))


# Traverser-v0's movable rigid blocks (docs/evogym.md#traverser-v0-blocks): (x, y, side) of block_0 ..
# block_26
TRAVERSER_BLOCKS = (
    (20, 1, 3),
    (24, 1, 3),
    (27, 1, 2),
    (31, 1, 3),
    (34, 1, 3),
    (38, 1, 2),
    (41, 1, 3),
    (45, 1, 3),
    (21, 4, 3),
    (24, 4, 2),
    (26, 4, 1),
    (29, 4, 2),
    (31, 4, 3),
    (34, 4, 2),
    (36, 4, 2),
    (40, 4, 3),
    (43, 4, 2),
    (46, 4, 3),
    (20, 7, 2),
    (23, 7, 2),
    (26, 7, 2),
    (29, 7, 2),
    (32, 7, 2),
    (35, 7, 2),
    (38, 7, 2),
    (41, 7, 2),
    (44, 7, 2),
)


@functools.cache
def _traverser_world() -> WorldSpec:
    _, ground = load_world("Traverser-v0")
    blocks = [placed(load_object(f"rigid_{n}x{n}"), f"block_{i}", x, y) for i, (x, y, n) in enumerate(TRAVERSER_BLOCKS)]
    return WorldSpec(robot_start=(1, 9), layouts=(tuple(sort_objects(list(ground) + blocks)),))


def catcher_layout(offset) -> int:
    """Index of Catcher's layout for the voxel offset (dx, dy), dx in -6..4, dy in 0..5."""
    ox, oy = int(offset[0]), int(offset[1])
    if ox not in CATCHER_X or oy not in CATCHER_Y:
        raise ValueError(f"Catcher-v0 package_offset must have dx in -6..4 and dy in 0..5, got {(ox, oy)}")
    return CATCHER_X.index(ox) * len(CATCHER_Y) + CATCHER_Y.index(oy)


def _catcher_obs(s):  # Catcher-v0's head; BeamToppler-v0 and BeamSlider-v0 with the beam for the package
    return [s.pkg_com - s.robot_com, s.robot_vcom, s.pkg_vcom, s.pkg_ort[None]]


def _dx(pre: Snapshot, post: Snapshot, i: int = 0):
    return post.robot_com[i] - pre.robot_com[i]


def _finish_line(reward, post, flips, line=99 * 0.1):
    """Walker, Carrier and Pusher: +1 and terminated once the robot's COM passes x = 99 voxels."""
    done = post.robot_com[0] > line
    return reward + jnp.where(done, 1.0, 0.0), done, flips


def _walker(pre, post, flips):
    return _finish_line(_dx(pre, post), post, flips)


def _climb(line):
    """Climber-v0/v1: Δy of the robot; +1 and terminated once its COM's y passes `line`."""

    def reward(pre, post, flips):
        r = _dx(pre, post, 1)
        done = post.robot_com[1] > line
        return r + jnp.where(done, 1.0, 0.0), done, flips

    return reward


def _carrier(pre, post, flips):
    r = 0.5 * (post.pkg_com[0] - pre.pkg_com[0]) + 0.5 * _dx(pre, post)
    r = r + jnp.where(post.pkg_com[1] < 3.0 * 0.1, mul(10.0, post.pkg_com[1] - pre.pkg_com[1]), 0.0)
    return _finish_line(r, post, flips)


def _push_terms(pre, post):
    gap_pre = jnp.abs(pre.robot_com[0] - pre.pkg_com[0])
    gap_post = jnp.abs(post.robot_com[0] - post.pkg_com[0])
    r = mul(0.75, post.pkg_com[0] - pre.pkg_com[0]) + 0.5 * _dx(pre, post) + (gap_pre - gap_post)
    return r + jnp.where(post.pkg_com[1] < 0.0, mul(10.0, post.pkg_com[1] - pre.pkg_com[1]), 0.0)


def _pusher(pre, post, flips):
    return _finish_line(_push_terms(pre, post), post, flips)


def _catcher(pre, post, flips):
    gap_pre = jnp.abs(pre.robot_com[0] - pre.pkg_com[0])
    gap_post = jnp.abs(post.robot_com[0] - post.pkg_com[0])
    r = gap_pre - gap_post
    r = r + jnp.where(post.pkg_com[1] < 5.0 * 0.1, mul(10.0, post.pkg_com[1] - pre.pkg_com[1]), 0.0)
    return r, jnp.array(False), flips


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


# ---------------------------------------------------------------------------------------------
# rewards shared by several tasks, and those of the further tasks (docs/evogym.md#the-further-tasks);
# thresholds are the float64 values EvoGym's expressions produce (docs/evogym.md#units-and-conventions),
# which matter only at exact ties


def _goal_and_fall(goal_x=None, goal_bonus=2.0, band=None, fall_y=None):
    """Δx of the robot, then a goal bonus past goal_x (terminated), then -3 and terminated when the
    orientation is inside `band` (open interval) or the COM's y is below fall_y, in that order."""

    def reward(pre, post, flips):
        r = _dx(pre, post)
        done = jnp.array(False)
        if goal_x is not None:
            goal = post.robot_com[0] > goal_x
            r, done = r + jnp.where(goal, goal_bonus, 0.0), done | goal
        if band is not None:
            flipped = (post.robot_ort > band[0]) & (post.robot_ort < band[1])
            r, done = r + jnp.where(flipped, -3.0, 0.0), done | flipped
        if fall_y is not None:
            fell = post.robot_com[1] < fall_y
            r, done = r + jnp.where(fell, -3.0, 0.0), done | fell
        return r, done, flips

    return reward


UPRIGHT = (np.pi / 2, 3 * np.pi / 2)  # "flipped over": pi/2 < ort < 3pi/2, with Python's pi


def _toward(target):
    """Balancer-v0/v1: progress towards the point `target` in x and in y, added."""
    tx, ty = target

    def reward(pre, post, flips):
        rx = jnp.abs(tx - pre.robot_com[0]) - jnp.abs(tx - post.robot_com[0])
        ry = jnp.abs(ty - pre.robot_com[1]) - jnp.abs(ty - post.robot_com[1])
        return rx + ry, jnp.array(False), flips

    return reward


def _thrower(pre, post, flips):
    m = mul(0.25, pre.robot_com[0] - post.robot_com[0])
    m = jnp.where(post.robot_com[0] < 0, -m, m)
    return (post.pkg_com[0] - pre.pkg_com[0]) + m, jnp.array(False), flips


def _lifter(pre, post, flips):
    r = mul(10.0, post.pkg_com[1] - pre.pkg_com[1])
    r = r + mul(10.0, jnp.abs(0.55 - pre.pkg_com[0]) - jnp.abs(0.55 - post.pkg_com[0]))
    r = r + jnp.where(post.robot_com[1] < 0.30000000000000004, mul(20.0, _dx(pre, post, 1)), 0.0)
    return r, jnp.array(False), flips


def _carrier_v1(pre, post, flips):
    # EvoGym first computes a package-to-table term and then overwrites it (docs/evogym.md#the-further-tasks):
    # no effect
    r = jnp.abs(4.0 - pre.robot_com[0]) - jnp.abs(4.0 - post.robot_com[0])
    h = jnp.where(post.pkg_com[0] > 2.0, 0.4, 0.6000000000000001)
    r = r + jnp.where(post.pkg_com[1] < h, mul(10.0, post.pkg_com[1] - pre.pkg_com[1]), 0.0)
    return r, jnp.array(False), flips


def _pusher_v1(pre, post, flips):  # Pusher-v0's terms with the finish line at 6.9
    return _finish_line(_push_terms(pre, post), post, flips, line=6.9)


def _beam_gap(pre, post):
    return jnp.abs(pre.pkg_com[0] - pre.robot_com[0]) - jnp.abs(post.pkg_com[0] - post.robot_com[0])


def _beam_finish(r, post, flips):
    done = post.pkg_com[0] < 0.2
    return r + jnp.where(done, 1.0, 0.0), done, flips


def _beam_toppler(pre, post, flips):
    r = _beam_gap(pre, post) + jnp.abs(post.pkg_com[0] - pre.pkg_com[0])
    r = r + mul(3.0, jnp.abs(post.pkg_com[1] - pre.pkg_com[1])) + mul(10.0, pre.pkg_com[1] - post.pkg_com[1])
    return _beam_finish(r, post, flips)


def _beam_slider(pre, post, flips):
    return _beam_finish(_beam_gap(pre, post) + (post.pkg_com[0] - pre.pkg_com[0]), post, flips)


# ---------------------------------------------------------------------------------------------
# BidirectionalWalker-v0's goals (docs/evogym.md#bidirectionalwalker-v0-goals)

GOAL_BUFFER = 32  # goals held at once; a list that runs past it is continued from the goal key


@struct.dataclass
class GoalState:
    """A goal list of any length: `buffer` holds goals base .. base + GOAL_BUFFER - 1 of it. When the
    list has not ended by the buffer's last goal (`closed` False: its walked distance is still below
    100), the next GOAL_BUFFER goals are drawn from `key` once the walker reaches it, so no episode can
    run past the buffer. A list given whole (replay's goals=) is closed from the start."""

    buffer: jnp.ndarray  # (GOAL_BUFFER,) int32 goal x positions, voxels
    base: jnp.ndarray  # () int32 list index of buffer[0]
    k: jnp.ndarray  # () int32 index of the current goal
    closed: jnp.ndarray  # () bool the list's end is known
    length: jnp.ndarray  # () int32 the list's length, where closed
    cur: jnp.ndarray  # () int32 the last drawn goal and the distance walked through it (the generator)
    dist: jnp.ndarray
    key: jnp.ndarray  # the generator's key for further goals


def _draw_goal_block(key, cur, dist, base):
    """GOAL_BUFFER more goals of EvoGym's generator (randrange(20, 50) until the walked distance
    reaches 100), from (cur, dist): the block, the new generator state and where the list ends."""
    key, sub = jax.random.split(key)
    g = jax.random.randint(sub, (GOAL_BUFFER,), 20, 50, jnp.int32)
    walked = dist + jnp.cumsum(jnp.abs(g - jnp.concatenate([cur[None], g[:-1]])))
    ends = walked >= 100
    length = base + jnp.argmax(ends).astype(jnp.int32) + 1
    return g, jnp.any(ends), length, g[-1], walked[-1], key


def draw_goals(key, goals=None) -> GoalState:
    """The goal list of one episode: drawn from `key` (EvoGym draws it from Python's `random`), or the
    given list of voxel x positions (replaying a recorded episode)."""
    zero = jnp.int32(0)
    if goals is not None:
        g = np.asarray(goals, dtype=np.int64).reshape(-1)
        if not 1 <= len(g) <= GOAL_BUFFER:
            raise ValueError(f"goals must list 1..{GOAL_BUFFER} goal x positions, got {len(g)}")
        buf = np.zeros(GOAL_BUFFER, np.int32)
        buf[: len(g)] = g
        return GoalState(
            jnp.asarray(buf),
            zero,
            zero,
            jnp.array(True),
            jnp.int32(len(g)),
            jnp.int32(g[-1]),
            jnp.int32(100),
            jax.random.PRNGKey(0),
        )
    buf, closed, length, cur, dist, key = _draw_goal_block(key, jnp.int32(35), zero, zero)
    return GoalState(buf, zero, zero, closed, length, cur, dist, key)


def _current_goal(gs: GoalState) -> jnp.ndarray:
    return gs.buffer[jnp.clip(gs.k - gs.base, 0, GOAL_BUFFER - 1)]


def _advance(gs: GoalState) -> GoalState:
    """The next goal; past the buffer's last one, the next block of the list."""
    gs = gs.replace(k=gs.k + 1)

    def refill(gs):
        base = gs.base + GOAL_BUFFER
        buf, closed, length, cur, dist, key = _draw_goal_block(gs.key, gs.cur, gs.dist, base)
        return gs.replace(buffer=buf, base=base, closed=closed, length=length, cur=cur, dist=dist, key=key)

    return jax.lax.cond((gs.k - gs.base >= GOAL_BUFFER) & ~gs.closed, refill, lambda g: g, gs)


def _goal_x(gs: GoalState, like) -> jnp.ndarray:
    return mul(_current_goal(gs).astype(like.dtype), 0.1)  # g * 0.1 in float64, as EvoGym


def _goal_obs(s: Snapshot) -> list:
    """[k, 0.1 g_k, 0.1 g_k - c_x] with the goal current at the start of the step."""
    gx = _goal_x(s.memo, s.robot_com)
    return [s.memo.k.astype(s.robot_com.dtype)[None], gx[None], (gx - s.robot_com[0])[None]]


def _biwalk(pre, post, gs: GoalState):
    """Reward for the last goal evaluated: a reached goal's progress gives way to the next goal's, and
    several goals can be reached in one step; +1 and terminated when the list is done."""

    def more(c):
        _, hit, gs = c
        return hit & ~(gs.closed & (gs.k >= gs.length))

    def one(c):
        _, _, gs = c
        gx = _goal_x(gs, post.robot_com)
        r = jnp.abs(gx - pre.robot_com[0]) - jnp.abs(gx - post.robot_com[0])
        hit = jnp.abs(gx - post.robot_com[0]) < 0.2
        return r, hit, jax.lax.cond(hit, _advance, lambda g: g, gs)

    r, _, gs = jax.lax.while_loop(more, one, (jnp.zeros_like(post.robot_com[0]), jnp.array(True), gs))
    done = gs.closed & (gs.k >= gs.length)
    return r + jnp.where(done, 1.0, 0.0), done, gs


def _shape(metric):
    def reward(pre, post, flips):
        return metric(pre, post), jnp.array(False), flips

    return reward


def _climber_v2(pre, post, flips):
    return _dx(pre, post, 1) + mul(0.2, _dx(pre, post)), jnp.array(False), flips


def _vcom_ort(s):
    return [s.robot_vcom, s.robot_ort[None]]


def _carry(name, start, max_steps, reward):
    """Carrier-v0/v1, Pusher-v0/v1, Thrower-v0: [vcom(r), c_p - c_r, vcom(p), relpos]."""
    return TaskSpec(
        name,
        _file_world(name, start),
        max_steps,
        lambda s: [s.robot_vcom, s.pkg_com - s.robot_com, s.pkg_vcom],
        lambda s: [],
        6,
        0,
        reward,
    )


def _traverse(name, start, max_steps, reward):
    """DownStepper-v0, PlatformJumper-v0, UpStepper-v0, ObstacleTraverser-v0/v1, Hurdler-v0, GapJumper-v0:
    [vcom, ort, relpos, floor D5]."""
    return TaskSpec(
        name,
        _file_world(name, start),
        max_steps,
        _vcom_ort,
        lambda s: [s.floor],
        3,
        11,
        reward,
        robot_orientation=True,
        floor_reach=5,
    )


def _shape_task(name, max_steps, metric):
    return TaskSpec(
        name,
        _file_world("ShapeChange", (7, 1)),
        max_steps,
        lambda s: [],
        lambda s: [],
        0,
        0,
        _shape(metric),
        shape_metrics=True,
    )


TASKS: dict[str, TaskSpec] = {
    "Walker-v0": TaskSpec(
        "Walker-v0", _file_world("Walker-v0", (1, 1)), 500, lambda s: [s.robot_vcom], lambda s: [], 2, 0, _walker
    ),
    "Climber-v0": TaskSpec(
        "Climber-v0",
        _file_world("Climber-v0", (1, 1)),
        400,
        lambda s: [s.robot_vcom],
        lambda s: [],
        2,
        0,
        _climb(86 * 0.1),
    ),
    "DownStepper-v0": _traverse("DownStepper-v0", (1, 11), 500, _goal_and_fall(74 * 0.1, band=UPRIGHT)),
    "Carrier-v0": _carry("Carrier-v0", (1, 1), 500, _carrier),
    "Pusher-v0": _carry("Pusher-v0", (1, 1), 500, _pusher),
    "Catcher-v0": TaskSpec(
        "Catcher-v0", _catcher_world, 400, _catcher_obs, lambda s: [], 7, 0, _catcher, package_orientation=True
    ),
    "PlatformJumper-v0": _traverse("PlatformJumper-v0", (1, 6), 1000, _goal_and_fall(band=UPRIGHT, fall_y=4 * 0.1)),
    "Flipper-v0": TaskSpec(
        "Flipper-v0",
        _file_world("Flipper-v0", (60, 1)),
        600,
        lambda s: [s.robot_ort[None]],
        lambda s: [],
        1,
        0,
        _flipper,
        robot_orientation=True,
    ),
    "Jumper-v0": TaskSpec(
        "Jumper-v0",
        _file_world("Jumper-v0", (32, 1)),
        500,
        lambda s: [s.robot_vcom],
        lambda s: [s.floor],
        2,
        5,
        _jumper,
        floor_reach=2,
    ),
    # the further tasks whose physics the first nine already need
    # (docs/evogym.md#physics-the-further-tasks-need)
    "Balancer-v0": TaskSpec(
        "Balancer-v0",
        _file_world("Balancer-v0", (15, 3)),
        600,
        lambda s: [s.robot_ort[None]],
        lambda s: [],
        1,
        0,
        _toward((1.7000000000000002, 0.5)),
        robot_orientation=True,
    ),
    "Balancer-v1": TaskSpec(
        "Balancer-v1",
        _file_world("Balancer-v1", (10, 1)),
        600,
        lambda s: [s.robot_ort[None]],
        lambda s: [],
        1,
        0,
        _toward((1.75, 0.6000000000000001)),
        robot_orientation=True,
    ),
    "UpStepper-v0": _traverse(
        "UpStepper-v0", (1, 1), 600, _goal_and_fall(6.9, band=(1.3089969389957472, 4.974188368183839))
    ),
    "ObstacleTraverser-v0": _traverse("ObstacleTraverser-v0", (2, 1), 1000, _goal_and_fall(7.9, band=UPRIGHT)),
    "ObstacleTraverser-v1": _traverse("ObstacleTraverser-v1", (2, 4), 1000, _goal_and_fall(5.9)),
    "Hurdler-v0": _traverse("Hurdler-v0", (2, 4), 1000, _goal_and_fall(band=UPRIGHT)),
    "GapJumper-v0": _traverse("GapJumper-v0", (1, 6), 1000, _goal_and_fall(fall_y=0.4)),
    "Thrower-v0": _carry("Thrower-v0", (1, 1), 300, _thrower),
    "AreaMaximizer-v0": _shape_task("AreaMaximizer-v0", 600, lambda a, b: mul(10.0, b.hull_area - a.hull_area)),
    "AreaMinimizer-v0": _shape_task("AreaMinimizer-v0", 600, lambda a, b: mul(10.0, a.hull_area - b.hull_area)),
    "WingspanMazimizer-v0": _shape_task("WingspanMazimizer-v0", 600, lambda a, b: b.extents[0] - a.extents[0]),
    "HeightMaximizer-v0": _shape_task("HeightMaximizer-v0", 500, lambda a, b: b.extents[1] - a.extents[1]),
    "Lifter-v0": TaskSpec(
        "Lifter-v0",
        _file_world("Lifter-v0", (2, 3)),
        300,
        lambda s: [s.robot_vcom, s.pkg_com - s.robot_com, s.pkg_vcom, s.pkg_ort[None]],
        lambda s: [],
        7,
        0,
        _lifter,
        package_orientation=True,
    ),
    "Carrier-v1": _carry("Carrier-v1", (1, 4), 1000, _carrier_v1),
    "Pusher-v1": _carry("Pusher-v1", (13, 1), 600, _pusher_v1),
    "BeamToppler-v0": TaskSpec(
        "BeamToppler-v0",
        _file_world("BeamToppler-v0", (1, 1)),
        1000,
        _catcher_obs,
        lambda s: [],
        7,
        0,
        _beam_toppler,
        package_orientation=True,
    ),
    "BeamSlider-v0": TaskSpec(
        "BeamSlider-v0",
        _file_world("BeamSlider-v0", (1, 1)),
        1000,
        _catcher_obs,
        lambda s: [],
        7,
        0,
        _beam_slider,
        package_orientation=True,
    ),
    "BidirectionalWalker-v0": TaskSpec(
        "BidirectionalWalker-v0",
        _file_world("BidirectionalWalker-v0", (33, 1)),
        1000,
        lambda s: [s.robot_vcom],
        _goal_obs,
        2,
        3,
        _biwalk,
        init_memo=draw_goals,
    ),
    "Traverser-v0": TaskSpec(
        "Traverser-v0",
        _traverser_world,
        600,
        _vcom_ort,
        lambda s: [s.floor],
        3,
        11,
        _goal_and_fall(5.9),
        robot_orientation=True,
        floor_reach=5,
    ),
    # objects mixing fixed and soft cells (docs/evogym.md#physics-the-further-tasks-need): a sagging bridge,
    # a soft cave, soft pipe walls
    "BridgeWalker-v0": TaskSpec(
        "BridgeWalker-v0",
        _file_world("BridgeWalker-v0", (2, 5)),
        500,
        _vcom_ort,
        lambda s: [],
        3,
        0,
        _goal_and_fall(6.0, goal_bonus=1.0),
        robot_orientation=True,
    ),
    "CaveCrawler-v0": TaskSpec(
        "CaveCrawler-v0",
        _file_world("CaveCrawler-v0", (1, 2)),
        1000,
        lambda s: [s.robot_vcom],
        lambda s: [s.floor, s.ceiling],
        2,
        22,
        _goal_and_fall(6.9, goal_bonus=1.0),
        floor_reach=5,
        ceiling_reach=5,
    ),
    "Climber-v1": TaskSpec(
        "Climber-v1", _file_world("Climber-v1", (1, 1)), 600, lambda s: [s.robot_vcom], lambda s: [], 2, 0, _climb(6.5)
    ),
    "Climber-v2": TaskSpec(
        "Climber-v2",
        _file_world("Climber-v2", (1, 1)),
        1000,
        _vcom_ort,
        lambda s: [s.ceiling],
        3,
        7,
        _climber_v2,
        robot_orientation=True,
        ceiling_reach=3,
    ),
}

ALIASES = {"WingspanMaximizer-v0": "WingspanMazimizer-v0"}  # EvoGym registers the misspelling


def get_task(name: str) -> TaskSpec:
    name = ALIASES.get(name, name)
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(TASKS)}")
    return TASKS[name]

"""
The robot's high-level actions on a freshly built world: PICK and SWEEP, by name.

Names
-----
* ``'pick'``: the paper's PICK at the perception heuristic's pick point (the highest
  exposed surface of the front layer, ``itrs_ros.core.perception.pick_location``).
* ``'pick@Z'``: PICK with the plunger centred at height Z m on the front layer (the
  front-layer surface nearest Z). Aliases ``'pick_low' = 'pick@0.4'``,
  ``'pick_mid' = 'pick@1.2'``, ``'pick_high' = 'pick@2.0'``.
* ``'sweep'``: the paper's SWEEP, base rollers reaching 1.0 m ahead of the robot.
* ``'sweep@D'``: SWEEP reaching D m. Aliases ``'sweep_short' = 'sweep@0.5'``,
  ``'sweep_long' = 'sweep@1.6'``.

The robot
---------
The robot is not a body in the world: it drives up to the pile, so its front edge is
``robot_gap`` (5 cm) in front of the nearest box. A box whose centre passes
``unload_margin`` (10 cm) beyond the robot's front (onto the robot) is unloaded and
removed from the world.

PICK: the plunger footprint (``itrs_ros.core.perception`` PLUNGER_WIDTH x PLUNGER_HEIGHT,
0.8 m x 0.5 m) is centred on the pick point, on the pick surface. It grabs every
dynamic box whose front (its axis-aligned near face) lies from ``reach_in_front``
(0.3 m) before to ``grab_tolerance`` (10 cm) behind the pick surface and whose x-z
extent the footprint covers by at least ``min_cover`` of the box's face (or of the
footprint). Each grabbed box is held by a
fixed constraint (``plunger_force`` max) to a collision-free, mass-0 anchor that is
moved every step: up ``lift`` in 0.1 s, then out along -y at ``pull_speed`` until the
boxes are past the robot's front. Boxes that the constraint could not pull out are
released. A pick with no valid pick point does nothing.

SWEEP: every step, each dynamic box touching the floor (its lowest point below 2 cm)
whose near face is within the reach ahead of the robot's front is pushed along -y with
``roller_friction`` x its weight while slower than ``roller_speed``: traction capped
by the rollers' friction. Boxes loaded from above resist it; a free box is carried
out. The rollers run for (reach + 0.5 m) / roller_speed.

Both actions then settle the world (rest criterion in ``world``). Dropped boxes,
damage and unloaded boxes are tracked every 4 steps (1/60 s); see ``outcome``.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
import re

from itrs_ros.core import perception
import numpy as np
import pybullet as p
from sim_bridge.outcome import RewardWeights
from sim_bridge.world import box_aabbs, World

ALIASES: dict[str, str] = {
    'pick_low': 'pick@0.4',
    'pick_mid': 'pick@1.2',
    'pick_high': 'pick@2.0',
    'sweep_short': 'sweep@0.5',
    'sweep_long': 'sweep@1.6',
}
DEFAULT_SWEEP_REACH = 1.0
_PATTERN = re.compile(r'^(pick|sweep)(?:@(.+))?$')


@dataclass(frozen=True)
class ActionSpec:
    """A parsed action name."""

    name: str
    kind: str                       # 'pick' or 'sweep'
    target_z: float | None = None   # pick: plunger centre height, None = heuristic
    reach: float = DEFAULT_SWEEP_REACH   # sweep: how far ahead the rollers act [m]


def parse_action(name: str, height: float = 2.7) -> ActionSpec:
    """Parse an action name (see the module docstring); ValueError if malformed."""
    if not isinstance(name, str):
        raise ValueError(f'action name must be a string, got {name!r}')
    m = _PATTERN.match(ALIASES.get(name, name))
    if not m:
        raise ValueError(f"unknown action {name!r}: expected 'pick', 'sweep', 'pick@Z', "
                         f"'sweep@D' or one of {sorted(ALIASES)}")
    kind, arg = m.group(1), m.group(2)
    if arg is None:
        return ActionSpec(name=name, kind=kind)
    try:
        v = float(arg)
    except ValueError:
        raise ValueError(f'action {name!r}: parameter {arg!r} is not a number') from None
    if kind == 'pick':
        if not (math.isfinite(v) and 0.0 < v <= height):
            raise ValueError(f'action {name!r}: pick height must be in (0, {height}] m, got {arg}')
        return ActionSpec(name=name, kind='pick', target_z=v)
    if not (math.isfinite(v) and 0.0 < v <= 5.0):
        raise ValueError(f'action {name!r}: sweep reach must be in (0, 5] m, got {arg}')
    return ActionSpec(name=name, kind='sweep', reach=v)


@dataclass(frozen=True)
class ActionParams:
    """Robot parameters of the actions (SI units)."""

    robot_gap: float = 0.05
    unload_margin: float = 0.10
    plunger_width: float = perception.PLUNGER_WIDTH
    plunger_height: float = perception.PLUNGER_HEIGHT
    grab_tolerance: float = 0.10     # one 5 cm voxel of pick-point quantisation + 5 cm
    reach_in_front: float = 0.3
    min_cover: float = 0.3
    plunger_force: float = 600.0
    lift: float = 0.03
    pull_speed: float = 1.2
    roller_friction: float = 0.9
    roller_speed: float = 1.0

    def validate(self) -> None:
        for name, v in self.__dict__.items():
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f'ActionParams.{name} must be finite and > 0, got {v!r}')


@dataclass
class ActionResult:
    unloaded: int
    dropped: int
    damage: float
    steps: int
    grabbed: int = 0
    pick_point: tuple[float, float, float] | None = None

    def check(self, boxes_before: int, boxes_after: int) -> None:
        """
        Raise ValueError unless this can be a run from ``boxes_before`` boxes to ``boxes_after``.

        An outcome adopted from another simulator is checked so: a NaN damage or a
        negative count would otherwise become a stored reward.
        """
        for name in ('unloaded', 'dropped', 'steps', 'grabbed'):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f'action result {name} must be an integer >= 0, got {v!r}')
        if not (isinstance(self.damage, (int, float)) and math.isfinite(self.damage)
                and self.damage >= 0):
            raise ValueError(f'action result damage must be finite and >= 0, got {self.damage!r}')
        if self.pick_point is not None and not (
                len(self.pick_point) == 3 and all(math.isfinite(v) for v in self.pick_point)):
            raise ValueError(f'action result pick_point must be 3 finite values or null, got '
                             f'{self.pick_point!r}')
        # a box leaves the world unloaded or lost (lost boxes are dropped ones)
        if not boxes_before - self.unloaded - self.dropped <= boxes_after \
                <= boxes_before - self.unloaded:
            raise ValueError(f'action result unloads {self.unloaded} and drops {self.dropped} '
                             f'of {boxes_before} boxes, but {boxes_after} are left')


class _Tracker:
    """Per-box start height, lowest height and peak speed of the dynamic boxes."""

    def __init__(self, world: World, weights: RewardWeights) -> None:
        self.world = world
        self.w = weights
        ids = world.dynamic.copy()
        pos, _ = world.poses(ids)
        self.z0 = dict(zip(ids.tolist(), pos[:, 2].tolist()))
        self.zmin = dict(self.z0)
        self.vmax = dict.fromkeys(self.z0, 0.0)
        self.unloaded = 0
        self.lost = 0
        self.pos = pos
        self.ids = ids
        self.lin = np.zeros((ids.size, 3))
        self.before_remove = None

    def sample(self, robot_front: float, margin: float) -> None:
        wd = self.world
        ids = wd.dynamic.copy()
        pos, _ = wd.poses(ids)
        lin, _ = wd.velocities(ids)
        speed = np.sqrt((lin ** 2).sum(axis=1))
        for bid, z, v in zip(ids.tolist(), pos[:, 2].tolist(), speed.tolist()):
            if z < self.zmin[bid]:
                self.zmin[bid] = z
            if v > self.vmax[bid]:
                self.vmax[bid] = v
        out = pos[:, 1] < robot_front - margin
        lost = pos[:, 2] < -0.5                 # off the floor: never expected, counted
        for bid in ids[out | lost].tolist():
            if self.before_remove is not None:
                self.before_remove(bid)
            wd.remove(bid)
        self.unloaded += int(np.count_nonzero(out & ~lost))
        self.lost += int(np.count_nonzero(lost))
        keep = ~(out | lost)
        self.ids, self.pos, self.lin = ids[keep], pos[keep], lin[keep]

    def dropped(self) -> int:
        return sum(1 for b, z in self.zmin.items() if self.z0[b] - z > self.w.drop_height) \
            + self.lost

    def damage(self) -> float:
        return float(sum(max(0.0, v - self.w.damage_speed) for v in self.vmax.values()))


def robot_front(world: World) -> float:
    """Return y of the robot's front edge: ``robot_gap`` before the nearest box (0 if none)."""
    ids = world.box_ids()
    if ids.size == 0:
        return 0.0
    pos, orn = world.poses(ids)
    lo, _ = box_aabbs(world.trailer.sizes[ids], pos, orn)
    return float(lo[:, 1].min())


def run_action(world: World, spec: ActionSpec, pick: perception.PickLocation | None,
               params: ActionParams, weights: RewardWeights) -> ActionResult:
    """Run ``spec`` on the (freshly built) world; ``pick`` is the PICK's target."""
    front = robot_front(world) - params.robot_gap
    tracker = _Tracker(world, weights)
    if spec.kind == 'pick':
        steps, grabbed = _pick(world, pick, front, params, tracker)
        pp = tuple(float(v) for v in pick.point) if pick is not None and pick.valid else None
    else:
        steps, grabbed = _sweep(world, spec.reach, front, params, tracker), 0
        pp = None
    steps += _settle(world, front, params, tracker)
    return ActionResult(unloaded=tracker.unloaded, dropped=tracker.dropped(),
                        damage=tracker.damage(), steps=steps, grabbed=grabbed, pick_point=pp)


def _settle(world: World, front: float, params: ActionParams, tracker: _Tracker) -> int:
    cfg = world.cfg
    limit = int(round(cfg.action_settle_seconds / cfg.time_step))
    taken = 0
    while taken < limit and world.dynamic.size:
        world.step(4)
        taken += 4
        tracker.sample(front, params.unload_margin)
        if taken >= 24 and taken % 12 == 0 and tracker.lin.size and \
                float(np.sqrt((tracker.lin ** 2).sum(axis=1)).max()) < cfg.rest_speed:
            break
    return taken


def _pick(world: World, pick: perception.PickLocation | None, front: float,
          params: ActionParams, tracker: _Tracker) -> tuple[int, int]:
    if pick is None or not pick.valid or world.dynamic.size == 0:
        return 0, 0
    c = world.client
    px, py, pz = (float(v) for v in pick.point)
    ids = world.dynamic
    pos, orn = world.poses(ids)
    lo, hi = box_aabbs(world.trailer.sizes[ids], pos, orn)
    fw, fh = params.plunger_width, params.plunger_height
    ox = np.clip(np.minimum(hi[:, 0], px + fw / 2) - np.maximum(lo[:, 0], px - fw / 2), 0, None)
    oz = np.clip(np.minimum(hi[:, 2], pz + fh / 2) - np.maximum(lo[:, 2], pz - fh / 2), 0, None)
    cover = ox * oz
    face = (hi[:, 0] - lo[:, 0]) * (hi[:, 2] - lo[:, 2])
    # Boxes standing out in front of the pick surface meet the plunger first.
    near = (lo[:, 1] >= py - params.reach_in_front) & (lo[:, 1] <= py + params.grab_tolerance)
    grab = near & ((cover >= params.min_cover * face) | (cover >= params.min_cover * fw * fh))
    grabbed = np.nonzero(grab)[0]
    if grabbed.size == 0:
        return 0, 0
    anchor = p.createMultiBody(0.0, -1, -1, [px, py, pz], physicsClientId=c)
    cons = {}
    for k in grabbed.tolist():
        bid = int(ids[k])
        cid = p.createConstraint(anchor, -1, world.body_of[bid], -1, p.JOINT_FIXED, [0, 0, 0],
                                 parentFramePosition=(pos[k] - [px, py, pz]).tolist(),
                                 childFramePosition=[0, 0, 0],
                                 parentFrameOrientation=orn[k].tolist(),
                                 childFrameOrientation=[0, 0, 0, 1], physicsClientId=c)
        p.changeConstraint(cid, maxForce=params.plunger_force, physicsClientId=c)
        cons[bid] = cid

    def release(bid: int) -> None:      # a box leaves the world: free its constraint first
        cid = cons.pop(bid, None)
        if cid is not None:
            p.removeConstraint(cid, physicsClientId=c)

    tracker.before_remove = release
    dt = world.cfg.time_step
    lift_steps = max(1, int(round(0.1 / dt)))
    y_end = front - params.unload_margin - 0.3
    pull_steps = max(1, int(math.ceil((py - y_end) / params.pull_speed / dt)))
    hold_steps = int(round(0.1 / dt))
    total = lift_steps + pull_steps + hold_steps
    for s in range(1, total + 1):
        if s <= lift_steps:
            y, z = py, pz + params.lift * s / lift_steps
        else:
            f = min(1.0, (s - lift_steps) / pull_steps)
            y, z = py + (y_end - py) * f, pz + params.lift
        p.resetBasePositionAndOrientation(anchor, [px, y, z], [0, 0, 0, 1], physicsClientId=c)
        world.step(1)
        if s % 4 == 0 or s == total:
            tracker.sample(front, params.unload_margin)
    tracker.before_remove = None
    for cid in cons.values():
        p.removeConstraint(cid, physicsClientId=c)
    p.removeBody(anchor, physicsClientId=c)
    return total, int(grabbed.size)


def _sweep(world: World, reach: float, front: float, params: ActionParams,
           tracker: _Tracker) -> int:
    c = world.client
    dt = world.cfg.time_step
    total = int(math.ceil((reach + 0.5) / params.roller_speed / dt))
    g = 9.81
    sizes = world.trailer.sizes
    masses = world.trailer.masses
    push: list[tuple[int, float]] = []
    for s in range(total):
        if s % 4 == 0:
            ids = tracker.ids
            push = []
            if ids.size:
                pos, orn = world.poses(ids)
                lo, _ = box_aabbs(sizes[ids], pos, orn)
                on = (lo[:, 2] < 0.02) & (lo[:, 1] < front + reach) & \
                    (tracker.lin[:, 1] > -params.roller_speed)
                push = [(int(b), params.roller_friction * float(masses[b]) * g, pos[k].tolist())
                        for k, b in zip(np.nonzero(on)[0].tolist(), ids[on].tolist())]
        for bid, f, at in push:
            body = world.body_of.get(bid)
            if body is not None:
                p.applyExternalForce(body, -1, [0.0, -f, 0.0], at, p.WORLD_FRAME,
                                     physicsClientId=c)
        world.step(1)
        if s % 4 == 3:
            tracker.sample(front, params.unload_margin)
    return total

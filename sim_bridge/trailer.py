"""
Seeded generator of loaded trailers.

Frame (as ``itrs_msgs/msg/VoxelGrid.msg``): x across the trailer from the left wall,
y depth from the open end (the robot's side) to the back wall at y = depth, z up from
the floor. Trailers are loaded from the back wall towards the door, so the wall face
the robot sees is the front of the last loaded layer.

What stands (measured with a prototype pile in PyBullet before this module): wall layers
are flush (every box of a layer has the same depth along y), columns hold one box type,
column gaps are 6-20 mm, 1 mm vertical clearance between stacked boxes, yaw within
+-5 mrad, 10 mm between layers less +-2 mm jitter; fallen boxes are placed on the floor
in front of the face with a footprint non-overlap check. The front layer is partial:
its columns are filled in a random order with random heights until the box count is
reached, which gives the ragged face. The pile is then settled by the world
(``world.settle``; rest criterion there).

The same (seed, n_boxes, config) gives the same trailer in any process: all randomness
comes from ``numpy.random.default_rng(seed)`` in a fixed order, and ``Trailer.digest``
hashes the generated boxes to check it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
import hashlib
import json
import math

import numpy as np

N_BOXES_MIN = 10
N_BOXES_MAX = 1000


@dataclass(frozen=True)
class BoxType:
    """A box type: size along x (width), y (depth) and z (height) in metres."""

    name: str
    size: tuple[float, float, float]

    @property
    def volume(self) -> float:
        return self.size[0] * self.size[1] * self.size[2]


# Two depths (0.40 m, 0.45 m) so that each wall layer is flush; mean volume ~0.07 m^3,
# the perception's normalised box volume.
DEFAULT_BOX_TYPES: tuple[BoxType, ...] = (
    BoxType('small', (0.40, 0.40, 0.30)),
    BoxType('flat', (0.60, 0.40, 0.25)),
    BoxType('cube', (0.45, 0.40, 0.45)),
    BoxType('narrow', (0.30, 0.45, 0.40)),
    BoxType('medium', (0.50, 0.45, 0.35)),
    BoxType('tall', (0.40, 0.45, 0.55)),
)


@dataclass(frozen=True)
class TrailerConfig:
    """Geometry and physics parameters of the trailer world (SI units)."""

    width: float = 2.5
    height: float = 2.7
    depth: float | None = None          # None: the pile's depth + front_space, to 0.1 m
    front_space: float = 1.7            # m of trailer in front of the wall face
    box_types: tuple[BoxType, ...] = DEFAULT_BOX_TYPES
    density_range: tuple[float, float] = (40.0, 220.0)    # kg/m^3
    friction_range: tuple[float, float] = (0.4, 0.7)      # box lateral friction
    floor_friction: float = 0.8
    fallen_fraction_max: float = 0.05   # up to this share of the boxes lie on the floor
    fallen_max: int = 6                 # and at most this many
    fallen_zone: float = 1.2            # m of floor in front of the face that they share
    fallen_stacked: float = 0.0         # share of them lying on another fallen box (a heap)
    column_gap: tuple[float, float] = (0.006, 0.020)
    layer_gap: float = 0.010
    # Simulation
    time_step: float = 1.0 / 240.0
    solver_iterations: int = 50
    static_margin: float = 1.5          # boxes this far behind the face are static (mass 0)
    rest_speed: float = 0.02            # m/s: at rest when every dynamic box is slower
    settle_max_seconds: float = 3.0     # initial settle limit
    action_settle_seconds: float = 0.5  # settle limit after an action's motion

    def validate(self) -> None:
        for name in ('width', 'height', 'front_space', 'floor_friction', 'layer_gap',
                     'time_step', 'static_margin', 'rest_speed', 'settle_max_seconds',
                     'action_settle_seconds'):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f'TrailerConfig.{name} must be finite and > 0, got {v!r}')
        if self.depth is not None and not (math.isfinite(self.depth) and self.depth > 0):
            raise ValueError(f'TrailerConfig.depth must be None or finite > 0, got {self.depth!r}')
        if not (math.isfinite(self.fallen_zone) and 0.3 <= self.fallen_zone <= 3.0):
            raise ValueError(
                f'TrailerConfig.fallen_zone must be in [0.3, 3.0] m, got {self.fallen_zone!r}')
        if not (math.isfinite(self.fallen_stacked) and 0.0 <= self.fallen_stacked <= 0.5):
            raise ValueError('TrailerConfig.fallen_stacked must be in [0, 0.5], '
                             f'got {self.fallen_stacked!r}')
        if isinstance(self.fallen_max, bool) or int(self.fallen_max) != self.fallen_max \
                or self.fallen_max < 1:
            raise ValueError(
                f'TrailerConfig.fallen_max must be an integer >= 1, got {self.fallen_max!r}')
        if not (0.0 <= self.fallen_fraction_max <= 0.5):
            raise ValueError('TrailerConfig.fallen_fraction_max must be in [0, 0.5], '
                             f'got {self.fallen_fraction_max!r}')
        for name in ('density_range', 'friction_range', 'column_gap'):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
                raise ValueError(f'TrailerConfig.{name} must be 0 < lo <= hi, got {(lo, hi)!r}')
        if int(self.solver_iterations) < 1:
            raise ValueError(f'TrailerConfig.solver_iterations must be >= 1, '
                             f'got {self.solver_iterations!r}')
        if not self.box_types:
            raise ValueError('TrailerConfig.box_types is empty')
        for bt in self.box_types:
            if len(bt.size) != 3 or not all(math.isfinite(s) and 0 < s < 2 for s in bt.size):
                raise ValueError(f'box type {bt.name!r} has bad size {bt.size!r}')

    def to_json(self) -> dict:
        d = asdict(self)
        # Fields added after the first datasets were recorded are written only when set,
        # so those trailers keep their digests (and so their state ids).
        for name in _LATER_FIELDS:
            if d[name] == TrailerConfig.__dataclass_fields__[name].default:
                del d[name]
        d['box_types'] = [[bt.name, list(bt.size)] for bt in self.box_types]
        return d

    @classmethod
    def from_json(cls, d: dict) -> 'TrailerConfig':
        d = dict(d)
        d['box_types'] = tuple(BoxType(n, tuple(s)) for n, s in d['box_types'])
        for k in ('density_range', 'friction_range', 'column_gap'):
            d[k] = tuple(d[k])
        return cls(**d)

    def digest(self) -> str:
        return hashlib.sha256(json.dumps(self.to_json(), sort_keys=True).encode()).hexdigest()[:16]


_LATER_FIELDS = ('fallen_zone', 'fallen_stacked')


@dataclass
class Trailer:
    """A generated trailer: per-box arrays in creation order (index = box id)."""

    seed: int
    n_boxes: int
    config: TrailerConfig
    depth: float                   # trailer depth along y [m]
    sizes: np.ndarray              # (n, 3) full extents in the box frame
    masses: np.ndarray             # (n,) kg
    frictions: np.ndarray          # (n,)
    type_index: np.ndarray         # (n,) index into config.box_types
    fallen: np.ndarray             # (n,) bool: lies on the floor in front of the face
    positions: np.ndarray          # (n, 3) initial centres
    orientations: np.ndarray       # (n, 4) initial quaternions (x, y, z, w)

    def digest(self) -> str:
        h = hashlib.sha256()
        h.update(json.dumps([self.seed, self.n_boxes, self.config.digest(), self.depth]).encode())
        for a in (self.sizes, self.masses, self.frictions, self.type_index, self.fallen,
                  self.positions, self.orientations):
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()


def _yaw_quat(yaw: float, roll: float = 0.0) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) of a roll about x followed by a yaw about z."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    # q = q_yaw * q_roll
    return (cy * sr, sy * sr, sy * cr, cy * cr)


def _half_extents(width: float, depth: float, yaw: float) -> tuple[float, float]:
    """Half extents along x and y of a yawed footprint, with 1 cm of clearance."""
    c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
    return (width * c + depth * s) / 2 + 0.01, (width * s + depth * c) / 2 + 0.01


def _overlap(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
    """Whether two boxes (lo, hi) per axis, (x0, x1, y0, y1[, z0, z1]), overlap."""
    return all(a[i] < b[i + 1] and b[i] < a[i + 1] for i in range(0, len(a), 2))


def generate_trailer(seed: int, n_boxes: int, config: TrailerConfig | None = None) -> Trailer:
    """Generate the trailer of ``seed`` holding exactly ``n_boxes`` boxes."""
    config = config or TrailerConfig()
    config.validate()
    if isinstance(n_boxes, bool) or not isinstance(n_boxes, (int, np.integer)):
        raise ValueError(f'n_boxes must be an integer, got {n_boxes!r}')
    if not (N_BOXES_MIN <= n_boxes <= N_BOXES_MAX):
        raise ValueError(f'n_boxes must be in [{N_BOXES_MIN}, {N_BOXES_MAX}], got {n_boxes}')
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f'seed must be a non-negative integer, got {seed!r}')
    n_boxes, seed = int(n_boxes), int(seed)
    rng = np.random.default_rng(seed)
    W, H = config.width, config.height
    types = config.box_types
    depths = sorted({bt.size[1] for bt in types})
    n_fallen = int(rng.integers(1, max(1, min(config.fallen_max, int(round(
        config.fallen_fraction_max * n_boxes)))) + 1))
    n_wall = n_boxes - n_fallen

    # Walls from the back, in a local y measured from the back wall towards the door.
    layers: list[list[tuple[int, float, list[float]]]] = []   # (type, x_centre, [z bottoms])
    layer_depths: list[float] = []
    placed = 0
    while placed < n_wall:
        d = depths[int(rng.integers(len(depths)))]
        fits = [i for i, bt in enumerate(types) if bt.size[1] == d]
        cols: list[tuple[int, float, list[float]]] = []
        x = float(rng.uniform(*config.column_gap))
        while True:
            options = [i for i in fits if x + types[i].size[0] + 0.006 <= W]
            if not options:
                break
            ti = options[int(rng.integers(len(options)))]
            w, _, h = types[ti].size
            n_stack = int((H - 0.03) // (h + 0.001))
            if rng.random() < 0.25:
                n_stack -= 1
            zs = [k * (h + 0.001) + 0.0005 for k in range(max(n_stack, 1))]
            cols.append((ti, x + w / 2, zs))
            x += w + float(rng.uniform(*config.column_gap))
        count = sum(len(c[2]) for c in cols)
        if placed + count > n_wall:
            # Partial front layer: columns in random order, random heights, bottom up.
            budget = n_wall - placed
            order = rng.permutation(len(cols))
            kept: dict[int, list[float]] = {}
            for ci in order:
                if budget <= 0:
                    break
                k = min(budget, int(rng.integers(1, len(cols[ci][2]) + 1)))
                kept[int(ci)] = cols[ci][2][:k]
                budget -= k
            while budget > 0:            # top up the kept columns if heights ran short
                for ci in sorted(kept):
                    full = cols[ci][2]
                    if budget > 0 and len(kept[ci]) < len(full):
                        kept[ci] = full[:len(kept[ci]) + 1]
                        budget -= 1
            cols = [(cols[ci][0], cols[ci][1], kept[ci]) for ci in sorted(kept)]
            count = sum(len(c[2]) for c in cols)
        layers.append(cols)
        layer_depths.append(d)
        placed += count
    pile_depth = sum(layer_depths) + config.layer_gap * len(layer_depths)
    depth = config.depth if config.depth is not None else \
        math.ceil((pile_depth + config.front_space) * 10 - 1e-9) / 10.0
    if depth < pile_depth + 0.6:
        raise ValueError(f'TrailerConfig.depth {depth} m cannot hold {n_boxes} boxes '
                         f'(pile {pile_depth:.2f} m + 0.6 m for fallen boxes)')

    sizes, tix, pos, orn, fallen = [], [], [], [], []
    y_back = depth - config.layer_gap / 2
    for cols, d in zip(layers, layer_depths):
        y_c = y_back - d / 2
        for ti, xc, zs in cols:
            w, dd, h = types[ti].size
            for zb in zs:
                sizes.append(types[ti].size)
                tix.append(ti)
                jy = float(rng.uniform(-0.002, 0.002))
                pos.append((xc, y_c + jy, zb + h / 2))
                orn.append(_yaw_quat(float(rng.uniform(-0.005, 0.005))))
                fallen.append(False)
        y_back -= d + config.layer_gap
    face = min(p[1] - s[1] / 2 for p, s in zip(pos, sizes))

    # Fallen boxes: lying on the floor up to fallen_zone in front of the face, no
    # overlaps; the last fallen_stacked share of them each on top of another fallen box,
    # and with fallen_stacked > 0, all the rest once the floor is full (a heap).
    n_stacked = int(round(config.fallen_stacked * n_fallen))
    rects: list[tuple[float, float, float, float]] = []     # x0, x1, y0, y1 footprints
    supports: list[tuple[float, float, float, float]] = []  # xc, yc, top z, yaw
    cells: list[tuple[float, ...]] = []                     # x0, x1, y0, y1, z0, z1 of each
    y_floor = max(face - config.fallen_zone, 0.05)          # the zone's far end
    tries = since_placed = 0
    while len(tix) < n_boxes:
        full = n_stacked > 0 and since_placed > 2000
        if (len(tix) >= n_boxes - n_stacked or full) and supports:
            k = int(rng.integers(len(supports)))
            sx, sy, top, syaw = supports.pop(k)
            ti = int(rng.integers(len(types)))
            w, d, h = types[ti].size
            yaw = syaw + float(rng.uniform(-0.3, 0.3))
            off = rng.uniform(-0.06, 0.06, size=2)
            ex, ey = _half_extents(w, d, yaw)
            y_hi = face - 0.02 - ey               # clear of the wall, inside the trailer
            xc = float(np.clip(sx + off[0], ex, W - ex))
            yc = float(min(max(sy + off[1], y_floor + ey), y_hi))
            cell = (xc - ex, xc + ex, yc - ey, yc + ey, top + 0.002, top + h + 0.002)
            if any(_overlap(cell, q) for q in cells):
                continue                      # would cut into a neighbour: drop this support
            cells.append(cell)
            sizes.append(types[ti].size)
            tix.append(ti)
            pos.append((xc, yc, top + h / 2 + 0.002))
            orn.append(_yaw_quat(yaw))
            fallen.append(True)
            supports.append((xc, yc, top + h + 0.002, yaw))
            continue
        tries += 1
        since_placed += 1
        ti = int(rng.integers(len(types)))
        w, d, h = types[ti].size
        on_side = bool(rng.random() < 0.5)
        # Mostly along or across the trailer (as boxes slide off a wall), +-0.35 rad.
        yaw = float(rng.uniform(-0.35, 0.35)) + (math.pi / 2 if rng.random() < 0.3 else 0.0)
        if on_side:                       # rolled 90 deg about x: local y points up
            fw, fd, fh = w, h, d
        else:
            fw, fd, fh = w, d, h
        ex, ey = _half_extents(fw, fd, yaw)
        y_lo, y_hi = y_floor + ey, face - 0.02 - ey
        if y_hi < y_lo or W - 2 * ex < 0:
            if tries > 10000:
                raise ValueError(f'cannot place {n_fallen} fallen boxes in front of the face')
            continue
        xc, yc = float(rng.uniform(ex, W - ex)), float(rng.uniform(y_lo, y_hi))
        r = (xc - ex, xc + ex, yc - ey, yc + ey)
        if any(_overlap(r, q) for q in rects):
            if tries > 10000:
                raise ValueError(f'cannot place {n_fallen} fallen boxes in front of the face')
            continue
        rects.append(r)
        since_placed = 0
        if n_stacked:
            supports.append((xc, yc, fh, yaw))
            cells.append((*r, 0.0, fh + 0.0005))
        sizes.append(types[ti].size)
        tix.append(ti)
        pos.append((xc, yc, fh / 2 + 0.0005))
        orn.append(_yaw_quat(yaw, math.pi / 2 if on_side else 0.0))
        fallen.append(True)

    sizes_a = np.array(sizes, dtype=np.float64)
    vol = sizes_a.prod(axis=1)
    masses = vol * rng.uniform(*config.density_range, size=n_boxes)
    frictions = rng.uniform(*config.friction_range, size=n_boxes)
    return Trailer(seed=seed, n_boxes=n_boxes, config=config, depth=float(depth),
                   sizes=sizes_a, masses=masses, frictions=frictions,
                   type_index=np.array(tix, dtype=np.int64), fallen=np.array(fallen),
                   positions=np.array(pos, dtype=np.float64),
                   orientations=np.array(orn, dtype=np.float64))

"""
The PyBullet world of one trailer: build a state from recorded poses, step, capture.

A state is a :class:`StateRecord`: which boxes are still in the trailer and their
poses and velocities as PyBullet reported them. Every action starts from
:meth:`World.build` (``resetSimulation`` and every box recreated in box-id order at its
recorded pose and velocity). ``saveState``/``restoreState`` is not exact for
maximal-coordinate bodies; rebuilding is, and it makes a state's future a pure
function of its record, in any process (``test/sim/test_sim_world.py`` checks both).

Speed: boxes whose near face lies more than ``static_margin`` behind the wall face are
created static (mass 0). They cannot move until the face comes within the margin, so
a collapse cannot reach deeper than that boundary; they keep their recorded pose.

Rest criterion: every dynamic box slower than ``rest_speed`` (0.02 m/s), checked every
12 steps (1/20 s) after a minimum of 24 steps, up to a time limit.
"""

from __future__ import annotations

from dataclasses import dataclass
import hashlib

import numpy as np
import pybullet as p
from sim_bridge.trailer import Trailer

WALL = 0.1            # thickness of the trailer's floor, walls and ceiling [m]
FLOOR_FRONT = 3.0     # the floor continues this far out of the open end (the dock)


@dataclass(frozen=True)
class StateRecord:
    """Box ids still in the trailer, with poses and velocities, in box-id order."""

    ids: np.ndarray          # (k,) int64 box ids
    positions: np.ndarray    # (k, 3)
    orientations: np.ndarray  # (k, 4) x, y, z, w
    linear: np.ndarray       # (k, 3)
    angular: np.ndarray      # (k, 3)

    def digest(self) -> str:
        h = hashlib.sha256()
        for a in (self.ids, self.positions, self.orientations, self.linear, self.angular):
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()

    @property
    def n_boxes(self) -> int:
        return int(self.ids.size)


def initial_record(trailer: Trailer) -> StateRecord:
    n = trailer.n_boxes
    return StateRecord(ids=np.arange(n, dtype=np.int64), positions=trailer.positions.copy(),
                       orientations=trailer.orientations.copy(), linear=np.zeros((n, 3)),
                       angular=np.zeros((n, 3)))


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(k, 4) quaternions (x, y, z, w) to (k, 3, 3) rotation matrices."""
    q = np.asarray(q, dtype=np.float64)
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    n = x * x + y * y + z * z + w * w
    s = np.where(n > 0, 2.0 / n, 0.0)
    r = np.empty((q.shape[0], 3, 3))
    r[:, 0, 0] = 1 - s * (y * y + z * z)
    r[:, 0, 1] = s * (x * y - z * w)
    r[:, 0, 2] = s * (x * z + y * w)
    r[:, 1, 0] = s * (x * y + z * w)
    r[:, 1, 1] = 1 - s * (x * x + z * z)
    r[:, 1, 2] = s * (y * z - x * w)
    r[:, 2, 0] = s * (x * z - y * w)
    r[:, 2, 1] = s * (y * z + x * w)
    r[:, 2, 2] = 1 - s * (x * x + y * y)
    return r


def box_aabbs(sizes: np.ndarray, positions: np.ndarray, orientations: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounds (lo, hi), each (k, 3), of oriented boxes."""
    r = quat_to_matrix(orientations)
    half = np.einsum('kij,kj->ki', np.abs(r), sizes / 2.0)
    return positions - half, positions + half


def wall_face(lo: np.ndarray, hi: np.ndarray) -> float:
    """Return y of the wall face: nearest box front among boxes reaching above 0.6 m (else all)."""
    if lo.shape[0] == 0:
        return float('inf')
    tall = hi[:, 2] > 0.6
    return float(lo[tall, 1].min() if tall.any() else lo[:, 1].min())


class World:
    """One PyBullet DIRECT client holding one trailer's boxes."""

    def __init__(self, trailer: Trailer) -> None:
        # A stop signal can interrupt connect(): __del__ must still find a client id.
        self.client = -1
        self.client = p.connect(p.DIRECT)
        self.set_trailer(trailer)
        self.steps = 0

    def set_trailer(self, trailer: Trailer) -> None:
        """Use ``trailer`` for the next :meth:`build` (one client serves many trailers)."""
        self.trailer = trailer
        self.cfg = trailer.config
        self.body_of = {}
        self.dynamic = np.zeros(0, dtype=np.int64)

    def close(self) -> None:
        if self.client >= 0:
            try:
                p.disconnect(physicsClientId=self.client)
            except p.error:
                pass
            self.client = -1

    def __del__(self) -> None:
        self.close()

    # -- building -------------------------------------------------------------------
    def build(self, rec: StateRecord) -> None:
        """Recreate the world exactly from ``rec`` (fresh simulation, box-id order)."""
        c, cfg, t = self.client, self.cfg, self.trailer
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setPhysicsEngineParameter(fixedTimeStep=cfg.time_step,
                                    numSolverIterations=int(cfg.solver_iterations),
                                    deterministicOverlappingPairs=1, physicsClientId=c)
        W, H, D = cfg.width, cfg.height, t.depth
        slabs = [  # (half extents, centre) of floor, side walls, back wall, ceiling
            ((W / 2 + WALL, (D + FLOOR_FRONT) / 2 + WALL, WALL / 2),
             (W / 2, (D - FLOOR_FRONT) / 2, -WALL / 2)),
            ((WALL / 2, D / 2 + WALL, H / 2), (-WALL / 2, D / 2, H / 2)),
            ((WALL / 2, D / 2 + WALL, H / 2), (W + WALL / 2, D / 2, H / 2)),
            ((W / 2, WALL / 2, H / 2), (W / 2, D + WALL / 2, H / 2)),
            ((W / 2, D / 2, WALL / 2), (W / 2, D / 2, H + WALL / 2)),
        ]
        for half, centre in slabs:
            shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c)
            b = p.createMultiBody(0, shape, -1, centre, physicsClientId=c)
            p.changeDynamics(b, -1, lateralFriction=cfg.floor_friction, restitution=0.0,
                             physicsClientId=c)
        shapes: dict[int, int] = {}
        lo, hi = box_aabbs(t.sizes[rec.ids], rec.positions, rec.orientations)
        face = wall_face(lo, hi)
        static = lo[:, 1] > face + cfg.static_margin
        self.body_of = {}
        dyn = []
        for k, bid in enumerate(rec.ids.tolist()):
            ti = int(t.type_index[bid])
            if ti not in shapes:
                shapes[ti] = p.createCollisionShape(
                    p.GEOM_BOX, halfExtents=(t.sizes[bid] / 2).tolist(), physicsClientId=c)
            mass = 0.0 if static[k] else float(t.masses[bid])
            b = p.createMultiBody(mass, shapes[ti], -1, rec.positions[k].tolist(),
                                  rec.orientations[k].tolist(), useMaximalCoordinates=True,
                                  physicsClientId=c)
            p.changeDynamics(b, -1, lateralFriction=float(t.frictions[bid]), restitution=0.0,
                             physicsClientId=c)
            if not static[k]:
                p.resetBaseVelocity(b, rec.linear[k].tolist(), rec.angular[k].tolist(),
                                    physicsClientId=c)
                dyn.append(bid)
            self.body_of[bid] = b
        self.dynamic = np.array(dyn, dtype=np.int64)
        self.steps = 0

    # -- reading --------------------------------------------------------------------
    def box_ids(self) -> np.ndarray:
        return np.array(sorted(self.body_of), dtype=np.int64)

    def poses(self, ids: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Positions (k, 3) and orientations (k, 4) of ``ids`` (default: every box)."""
        return self._read(p.getBasePositionAndOrientation, ids, 4)

    def velocities(self, ids: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Return the linear and angular velocities, (k, 3) each, of ``ids`` (default: all)."""
        return self._read(p.getBaseVelocity, ids, 3)

    def _read(self, getter, ids: np.ndarray | None, width_b: int) -> tuple[np.ndarray, np.ndarray]:
        ids = self.box_ids() if ids is None else ids
        a_out = np.empty((len(ids), 3))
        b_out = np.empty((len(ids), width_b))
        for k, bid in enumerate(ids.tolist()):
            a_out[k], b_out[k] = getter(self.body_of[bid], physicsClientId=self.client)
        return a_out, b_out

    def capture(self) -> StateRecord:
        ids = self.box_ids()
        pos, orn = self.poses(ids)
        lin, ang = self.velocities(ids)
        return StateRecord(ids=ids, positions=pos, orientations=orn, linear=lin, angular=ang)

    def remove(self, bid: int) -> None:
        b = self.body_of.pop(int(bid))
        p.removeBody(b, physicsClientId=self.client)
        self.dynamic = self.dynamic[self.dynamic != bid]

    # -- stepping -------------------------------------------------------------------
    def step(self, n: int = 1) -> None:
        for _ in range(n):
            p.stepSimulation(physicsClientId=self.client)
        self.steps += n

    def max_dynamic_speed(self) -> float:
        if self.dynamic.size == 0:
            return 0.0
        lin, _ = self.velocities(self.dynamic)
        return float(np.sqrt((lin ** 2).sum(axis=1)).max())

    def settle(self, max_seconds: float, on_check=None) -> int:
        """Step until at rest (see the module docstring); return the steps taken."""
        limit = int(round(max_seconds / self.cfg.time_step))
        taken = 0
        while taken < limit:
            n = min(12, limit - taken)
            self.step(n)
            taken += n
            if on_check is not None:
                on_check()
            if taken >= 24 and self.max_dynamic_speed() < self.cfg.rest_speed:
                break
        return taken

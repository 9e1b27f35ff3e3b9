"""
Pictures of a recorded episode, rendered with PyBullet's CPU renderer (TinyRenderer).

The bag's ``/sim/boxes`` (visualization_msgs/MarkerArray, one oriented cube per box,
marker id = box id) holds every state's box poses; each state becomes one frame of
the trailer seen from its open end, where the robot stands. No GPU, no display.

  python -m itrs_ros.tools.render BAG OUT_DIR [--frames 24] [--size 480x360]

Seconds per frame: ``python -m bench.render_speed``.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
import json
from pathlib import Path
import sys
import time

import numpy as np

BOXES_TOPIC = '/sim/boxes'
TRAILER_WIDTH = 2.5        # m, sim_bridge.trailer.TrailerConfig's default
TRAILER_HEIGHT = 2.7
WALL_COLOUR = (0.55, 0.58, 0.62, 1.0)
FLOOR_COLOUR = (0.35, 0.35, 0.38, 1.0)


@dataclass(frozen=True)
class BoxFrame:
    """One state's boxes: ids (k,), positions (k, 3), orientations (k, 4) x y z w, sizes (k, 3)."""

    stamp_ns: int
    ids: np.ndarray
    positions: np.ndarray
    orientations: np.ndarray
    sizes: np.ndarray


def frame_from_markers(stamp_ns: int, markers) -> BoxFrame:
    """Return the boxes of one MarkerArray's markers (CUBE, ADD); others are skipped."""
    cubes = [m for m in markers if m.type == 1 and m.action == 0]
    return BoxFrame(
        stamp_ns=int(stamp_ns),
        ids=np.array([m.id for m in cubes], dtype=np.int64),
        positions=np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z]
                            for m in cubes], dtype=np.float64).reshape(-1, 3),
        orientations=np.array([[m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z,
                                m.pose.orientation.w] for m in cubes],
                              dtype=np.float64).reshape(-1, 4),
        sizes=np.array([[m.scale.x, m.scale.y, m.scale.z] for m in cubes],
                       dtype=np.float64).reshape(-1, 3))


def frames_from_bag(bag: str | Path) -> list[BoxFrame]:
    """Return every state's boxes recorded in ``bag``, in recording order."""
    from itrs_ros.tools.bag import read_messages
    frames = []
    for _, _, msg in read_messages(bag, [BOXES_TOPIC]):
        stamp = msg.markers[0].header.stamp if msg.markers else None
        ns = stamp.sec * 1_000_000_000 + stamp.nanosec if stamp is not None else 0
        frames.append(frame_from_markers(ns, msg.markers))
    return frames


class BoxRenderer:
    """A visual-only PyBullet scene of the trailer (floor, walls) and its boxes."""

    def __init__(self, width: int = 480, height: int = 360, depth: float | None = None):
        import pybullet as p
        self._p = p
        self.client = p.connect(p.DIRECT)
        self.width, self.height = int(width), int(height)
        self._depth = depth
        self._bodies: dict[int, int] = {}
        self._shapes: dict[tuple, int] = {}
        self._scenery: list[int] = []
        self._front = 0.0

    def _box(self, size, colour, position, orientation=(0.0, 0.0, 0.0, 1.0)) -> int:
        p = self._p
        key = (tuple(round(float(v), 4) for v in size), tuple(colour))
        shape = self._shapes.get(key)
        if shape is None:
            shape = p.createVisualShape(p.GEOM_BOX, halfExtents=[float(v) / 2 for v in size],
                                        rgbaColor=list(colour), physicsClientId=self.client)
            self._shapes[key] = shape
        return p.createMultiBody(baseMass=0, baseVisualShapeIndex=shape,
                                 basePosition=list(position), baseOrientation=list(orientation),
                                 physicsClientId=self.client)

    def _build_scenery(self, depth: float) -> None:
        w, h = TRAILER_WIDTH, TRAILER_HEIGHT
        self._scenery = [
            self._box((w, depth, 0.02), FLOOR_COLOUR, (w / 2, depth / 2, -0.01)),
            self._box((0.02, depth, h), WALL_COLOUR, (-0.01, depth / 2, h / 2)),
            self._box((0.02, depth, h), WALL_COLOUR, (w + 0.01, depth / 2, h / 2)),
            self._box((w, 0.02, h), WALL_COLOUR, (w / 2, depth + 0.01, h / 2)),
        ]

    def render(self, frame: BoxFrame) -> np.ndarray:
        """Return the frame as an (height, width, 3) uint8 RGB image."""
        p = self._p
        if not self._scenery:
            far = 4.0
            if len(frame.ids):
                far = float((frame.positions[:, 1] + frame.sizes.max(axis=1)).max())
                # The camera stays where the robot first stood: in front of the pile,
                # not at the open end of a deep trailer.
                self._front = max(0.0, float((frame.positions[:, 1]
                                              - frame.sizes.max(axis=1) / 2).min()))
            self._build_scenery(self._depth or far + 0.2)
        present = {int(i) for i in frame.ids}
        for box_id in list(self._bodies):
            if box_id not in present:                      # unloaded: gone from the trailer
                p.removeBody(self._bodies.pop(box_id), physicsClientId=self.client)
        for k, box_id in enumerate(frame.ids.tolist()):
            pos, orn = frame.positions[k].tolist(), frame.orientations[k].tolist()
            body = self._bodies.get(box_id)
            if body is None:
                shade = 0.85 + 0.15 * ((box_id * 37) % 11) / 10.0    # neighbours told apart
                colour = (0.72 * shade, 0.53 * shade, 0.32 * shade, 1.0)
                self._bodies[box_id] = self._box(frame.sizes[k], colour, pos, orn)
            else:
                p.resetBasePositionAndOrientation(body, pos, orn, physicsClientId=self.client)
        centre = TRAILER_WIDTH / 2
        view = p.computeViewMatrix(cameraEyePosition=[centre, self._front - 2.6, 2.3],
                                   cameraTargetPosition=[centre, self._front + 2.5, 0.9],
                                   cameraUpVector=[0, 0, 1])
        proj = p.computeProjectionMatrixFOV(fov=60, aspect=self.width / self.height, nearVal=0.1,
                                            farVal=30.0)
        _, _, rgba, _, _ = p.getCameraImage(self.width, self.height, view, proj,
                                            renderer=p.ER_TINY_RENDERER,
                                            physicsClientId=self.client)
        return np.asarray(rgba, dtype=np.uint8).reshape(self.height, self.width, 4)[:, :, :3]

    def close(self) -> None:
        try:
            self._p.disconnect(physicsClientId=self.client)
        except Exception:  # noqa: BLE001  (already disconnected)
            pass


def pick_frames(n_total: int, n_wanted: int) -> list[int]:
    """Return up to ``n_wanted`` indices spread evenly over ``n_total``, first and last kept."""
    if n_total <= 0:
        return []
    if n_wanted >= n_total:
        return list(range(n_total))
    spread = np.round(np.linspace(0, n_total - 1, max(n_wanted, 2))).astype(int)
    return sorted(set(spread.tolist()))


def render_episode(bag: str | Path, out_dir: str | Path, frames: int = 24,
                   size: tuple[int, int] = (480, 360), gif_seconds: float = 0.4) -> dict:
    """
    Render the bag's states to ``out_dir``: PNG frames, an animated GIF and a strip.

    Return what was written and the seconds each frame took to render.
    """
    from PIL import Image

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    states = frames_from_bag(bag)
    if not states:
        raise ValueError(f'{bag} has no {BOXES_TOPIC} messages: record that topic to render')
    chosen = pick_frames(len(states), frames)
    renderer = BoxRenderer(*size)
    images, seconds = [], []
    try:
        for n, index in enumerate(chosen):
            t0 = time.perf_counter()
            rgb = renderer.render(states[index])
            seconds.append(time.perf_counter() - t0)
            image = Image.fromarray(rgb)
            image.save(out / f'frame_{n:03d}.png')
            images.append(image)
    finally:
        renderer.close()
    gif = out / 'episode.gif'
    images[0].save(gif, save_all=True, append_images=images[1:], duration=int(gif_seconds * 1000),
                   loop=0)
    strip_n = pick_frames(len(images), 6)
    strip = Image.new('RGB', (size[0] * len(strip_n) // 2, size[1] // 2))
    for k, i in enumerate(strip_n):
        strip.paste(images[i].resize((size[0] // 2, size[1] // 2)), (k * size[0] // 2, 0))
    strip.save(out / 'episode_strip.png')
    return {'states': len(states), 'frames': len(images), 'gif': str(gif),
            'strip': str(out / 'episode_strip.png'),
            'seconds_per_frame_p50': float(np.median(seconds)),
            'seconds_per_frame_max': float(np.max(seconds))}


def _size(text: str) -> tuple[int, int]:
    w, _, h = text.partition('x')
    return int(w), int(h)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog='itrs_render', description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('bag')
    parser.add_argument('out_dir')
    parser.add_argument('--frames', type=int, default=24)
    parser.add_argument('--size', type=_size, default=(480, 360), help='WIDTHxHEIGHT pixels')
    args = parser.parse_args(argv)
    try:
        print(json.dumps(render_episode(args.bag, args.out_dir, args.frames, args.size), indent=2))
    except (ValueError, OSError) as exc:
        print(f'itrs_render: error: {exc}', file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())

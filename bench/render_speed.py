"""
Seconds per rendered episode frame (PyBullet's CPU renderer) at a given box count.

A fresh trailer's recorded boxes are rendered as they would empty, frame by frame,
with the renderer the main job's episode pictures use (``itrs_ros.tools.render``).

  python -m bench.render_speed [--boxes 300] [--frames 24] [--size 480x360]
"""

from __future__ import annotations

import argparse
import sys
import time

from itrs_ros.tools.render import _size, BoxFrame, BoxRenderer
import numpy as np


def bench(boxes: int, frames: int, size: tuple[int, int]) -> dict:
    """Time the renderer on a fresh trailer of ``boxes`` boxes, as its states empty."""
    from sim_bridge.trailer_sim import TrailerSimulator

    sim = TrailerSimulator(n_boxes=boxes, seed=0)
    sim.reset(0)
    record, sizes = sim.record(), sim.trailer().sizes
    sim.close()
    renderer = BoxRenderer(*size)
    seconds = []
    try:
        for k in range(frames):
            keep = slice(0, max(1, len(record.ids) - k * len(record.ids) // (2 * frames)))
            frame = BoxFrame(0, record.ids[keep], record.positions[keep],
                             record.orientations[keep], sizes[record.ids[keep]])
            t0 = time.perf_counter()
            renderer.render(frame)
            seconds.append(time.perf_counter() - t0)
    finally:
        renderer.close()
    return {'boxes': boxes, 'frames': frames, 'size': f'{size[0]}x{size[1]}',
            'seconds_per_frame_p50': float(np.median(seconds[1:] or seconds)),
            'seconds_per_frame_max': float(np.max(seconds)),
            'first_frame_seconds': float(seconds[0])}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--boxes', type=int, default=300, help='boxes of the trailer')
    parser.add_argument('--frames', type=int, default=24)
    parser.add_argument('--size', type=_size, default=(480, 360), help='WIDTHxHEIGHT pixels')
    args = parser.parse_args(argv)
    result = bench(args.boxes, args.frames, args.size)
    print(f'# python -m bench.render_speed --boxes {args.boxes} --frames {args.frames} '
          f"--size {result['size']}  (PyBullet TinyRenderer, CPU)")
    print(f"seconds per frame: p50 {result['seconds_per_frame_p50']:.3f}, "
          f"max {result['seconds_per_frame_max']:.3f} "
          f"(first {result['first_frame_seconds']:.3f})")
    return 0


if __name__ == '__main__':
    sys.exit(main())

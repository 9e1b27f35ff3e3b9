"""
Read recorded episode bags back: every message, or the stored outcomes as training tuples.

No rclpy: ``rosbags`` decodes with the itrs_msgs definitions.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from itrs_ros.nodes.rosbag_types import typestore
import numpy as np


def read_messages(path: str | Path,
                  topics: list[str] | None = None) -> Iterator[tuple[str, int, object]]:
    """(topic, timestamp_ns, deserialised message) in bag order."""
    from rosbags.rosbag2 import Reader
    store = typestore()
    with Reader(Path(path)) as reader:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        for conn, timestamp, raw in reader.messages(connections=conns):
            yield conn.topic, timestamp, store.deserialize_cdr(raw, conn.msgtype)


def offered_qos(path: str | Path) -> dict[str, list]:
    """Return, per topic, the QoS profiles its publishers offered as the bag recorded them."""
    from rosbags.rosbag2 import Reader
    with Reader(Path(path)) as reader:
        return {c.topic: list(c.ext.offered_qos_profiles) for c in reader.connections}


@dataclass(frozen=True)
class BagOutcome:
    state_id: int
    features: np.ndarray
    action: int
    reward: float
    boxes_unloaded: int
    boxes_dropped: int
    damage: float
    next_state_id: int
    trailer_empty: bool
    committed: bool
    action_name: str = ''


def outcomes(path: str | Path) -> list[BagOutcome]:
    """
    Return the simulator outcomes a bag carries (topic /itrs/outcomes): training data.

    Each (state_id, action) once: a trainer restarted on its store publishes the
    stored outcomes again for late subscribers, so a bag recorded across the restart
    holds some twice, alike.
    """
    found, seen = [], set()
    for _, _, m in read_messages(path, ['/itrs/outcomes']):
        if (int(m.state_id), int(m.action)) in seen:
            continue
        seen.add((int(m.state_id), int(m.action)))
        found.append(BagOutcome(int(m.state_id), np.asarray(m.features, dtype=np.float32),
                                int(m.action),
                                float(m.reward), int(m.boxes_unloaded), int(m.boxes_dropped),
                                float(m.damage),
                                int(m.next_state_id), bool(m.trailer_empty), bool(m.committed),
                                str(m.action_name)))
    return found

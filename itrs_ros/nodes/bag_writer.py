"""
Rosbag2 bags of unload episodes, written with ``rosbags``.

rosbag2 itself is not installable here. Messages arrive as CDR bytes from rclpy and
are stored as they are; the itrs_msgs definitions go into the bag, so standard ROS 2
tools read it. Reading bags back is ``itrs_ros.tools.bag``.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
import sqlite3
from typing import Any, Sequence

from itrs_ros.nodes.rosbag_types import typestore

# The recorded topics and their types (topic names as the default graph uses them).
TOPICS = {
    '/sim/voxel_grid': 'itrs_msgs/msg/VoxelGrid',
    '/sim/features': 'itrs_msgs/msg/Features',
    '/perception/features': 'itrs_msgs/msg/Features',
    '/decision/action': 'itrs_msgs/msg/Decision',
    '/itrs/outcomes': 'itrs_msgs/msg/Outcome',
    # standard types, for viewers (Foxglove opens the bag and draws them)
    '/sim/occupied_voxels': 'sensor_msgs/msg/PointCloud2',
    '/sim/boxes': 'visualization_msgs/msg/MarkerArray',
    '/perception/depth_image': 'sensor_msgs/msg/Image',
    '/perception/ehcpbu_prism': 'visualization_msgs/msg/Marker',
    '/decision/markers': 'visualization_msgs/msg/MarkerArray',
    '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',      # the trainer's pool health
    # the managed nodes' lifecycle transitions (a simulator or the decision node taken
    # out mid-run shows in the bag)
    '/simulator/transition_event': 'lifecycle_msgs/msg/TransitionEvent',
    '/trainer/transition_event': 'lifecycle_msgs/msg/TransitionEvent',
    '/decision/transition_event': 'lifecycle_msgs/msg/TransitionEvent',
}
STORAGES = ('mcap', 'sqlite3')


class BagWriter:
    """
    Append CDR messages to a new bag directory; ``close`` writes metadata.yaml.

    rosbags keeps an mcap bag's messages in memory until a 1 MB chunk is full, and a
    sqlite3 bag's in one transaction until close: a process killed before close left
    an empty .mcap file, or a database rolled back to no message (measured, 50 and 5000
    small messages). ``checkpoint`` puts everything written so far on disk, where
    ``itrs_ros.tools.bag_recover`` finds it after a crash.
    """

    def __init__(self, path: str | Path, storage: str = 'mcap'):
        from rosbags.rosbag2 import StoragePlugin, Writer
        if storage not in STORAGES:
            raise ValueError(f'storage must be one of {STORAGES}, got {storage!r}')
        self.path = Path(path)
        if self.path.exists():
            raise ValueError(f'bag path {self.path} exists already; bags are never overwritten')
        self.path.parent.mkdir(parents=True, exist_ok=True)
        plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
        self._writer = Writer(self.path, version=9, storage_plugin=plugin)
        self._writer.open()
        self._connections: dict[str, object] = {}
        self.counts: dict[str, int] = {}
        self.closed = False
        self.failed: str | None = None       # why the bag stopped taking messages, if it did

    def write(self, topic: str, msgtype: str, timestamp_ns: int, cdr: bytes,
              offered_qos: Sequence[Any] = ()) -> None:
        """
        Append one message (ignored once the bag is closed).

        ``offered_qos``, read with a topic's first message only, holds the QoS profiles
        its publishers offer (rclpy's ``QoSProfile`` or any object with its attributes);
        the bag keeps them as rosbag2 does, so that ``ros2 bag play`` offers the same (a
        transient-local subscriber matches no volatile player).
        """
        if self.closed or self.failed:
            return
        with self._storage_errors('write'):
            if topic not in self._connections:
                self.add_topic(topic, msgtype, [bag_qos(q) for q in offered_qos])
            self._writer.write(self._connections[topic], int(timestamp_ns), bytes(cdr))
            self.counts[topic] = self.counts.get(topic, 0) + 1

    def add_topic(self, topic: str, msgtype: str, profiles: Sequence[Any] = ()) -> None:
        """Add ``topic`` with its offered QoS as rosbags ``Qos`` profiles (``write`` does)."""
        self._connections[topic] = self._writer.add_connection(
            topic, msgtype, typestore=typestore(), offered_qos_profiles=list(profiles))

    def checkpoint(self) -> None:
        """
        Put every message written so far on disk, so that a crash does not lose it.

        The mcap storage's pending chunk is written out as it is (a chunk per
        checkpoint, the index at close as before); the sqlite3 storage commits. Both
        reach into the storage writers of rosbags, pinned in requirements.lock.
        """
        if self.closed or self.failed:
            return
        storage = self._writer.storage
        with self._storage_errors('checkpoint'):
            if hasattr(storage, 'close_chunk'):            # McapWriter
                if storage.chunk.msgs:
                    storage.close_chunk()
                storage.bio.flush()
                os.fsync(storage.bio.fileno())             # as sqlite's commit syncs
            else:                                          # Sqlite3Writer
                storage.conn.commit()

    def close(self) -> None:
        """Close the bag (idempotent): metadata.yaml is written now."""
        if not self.closed:
            self.closed = True
            with self._storage_errors('close'):
                self._writer.close()

    @contextlib.contextmanager
    def _storage_errors(self, what: str):
        # A full disk or a file size limit: the bag stops where it is (what the last
        # checkpoint put on disk stays there for bag_recover), and the caller goes on.
        try:
            yield
        except (OSError, sqlite3.Error) as exc:
            self.failed = self.failed or f'{what} failed: {exc}'


def bag_qos(profile: Any):
    """
    Return a QoS profile (rclpy's ``QoSProfile``) as rosbags records it in metadata.

    The policy enums share rmw's values on both sides. Discovery does not carry history
    or depth, so a publisher seen through the graph has history UNKNOWN and depth 0, as
    rosbag2 records them too.
    """
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability, QosTime)

    def duration(d) -> QosTime:
        ns = int(d.nanoseconds)
        return QosTime(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)

    return Qos(history=QosHistory(int(profile.history)), depth=int(profile.depth),
               reliability=QosReliability(int(profile.reliability)),
               durability=QosDurability(int(profile.durability)),
               deadline=duration(profile.deadline), lifespan=duration(profile.lifespan),
               liveliness=QosLiveliness(int(profile.liveliness)),
               liveliness_lease_duration=duration(profile.liveliness_lease_duration),
               avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions))

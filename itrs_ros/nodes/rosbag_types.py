"""
The itrs_msgs types for the ``rosbags`` library (bags are written without rosbag2).

The types are registered from the package's own .msg/.srv text, so the CDR that
rosbags writes is the CDR rclpy produces, and a bag carries the same definitions a
ROS 2 install would (``ros2 bag info`` / ``play`` read them).
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

MESSAGES = ('VoxelGrid', 'Features', 'Decision', 'Outcome')
SERVICES = ('Simulate', 'TrainStep', 'Reset')


def interface_dir() -> Path:
    """Return the installed share/itrs_msgs, else the source tree's itrs_msgs/."""
    try:
        from ament_index_python.packages import get_package_share_directory
        return Path(get_package_share_directory('itrs_msgs'))
    except Exception:  # not installed (e.g. a checkout without the colcon build)
        return Path(__file__).resolve().parents[2] / 'itrs_msgs'


def definitions() -> dict[str, str]:
    """Map each rosbags type name to its definition text (services split into halves)."""
    root = interface_dir()
    defs = {f'itrs_msgs/msg/{name}': (root / 'msg' / f'{name}.msg').read_text()
            for name in MESSAGES}
    for name in SERVICES:
        request, response = (root / 'srv' / f'{name}.srv').read_text().split('\n---\n')
        defs[f'itrs_msgs/srv/{name}_Request'] = request
        defs[f'itrs_msgs/srv/{name}_Response'] = response
    return defs


@lru_cache(maxsize=1)
def typestore():
    """Return a Jazzy typestore with every itrs_msgs type registered."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for typename, text in definitions().items():
        for parsed, fields in get_types_from_msg(text, typename).items():
            # The msg parser files 'pkg/srv/X' under 'pkg/srv/msg/X'; keep ROS's name.
            types[parsed.replace('/srv/msg/', '/srv/')] = fields
    store.register(types)
    return store

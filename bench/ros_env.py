"""The DDS environment every benchmark that starts ROS processes runs in."""

from __future__ import annotations

import os


def localhost_ros(domain_id: int | str) -> None:
    """Keep this run's DDS traffic on this machine, in its own domain, unless set already."""
    os.environ.setdefault('ROS_DOMAIN_ID', str(domain_id))
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')

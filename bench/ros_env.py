"""The DDS environment every benchmark that starts ROS processes runs in."""

from __future__ import annotations

import contextlib
import os
import subprocess


def localhost_ros(domain_id: int | str) -> None:
    """Keep this run's DDS traffic on this machine, in its own domain, unless set already."""
    os.environ.setdefault('ROS_DOMAIN_ID', str(domain_id))
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')


@contextlib.contextmanager
def synthetic_simulator(domain_id: int | str):
    """Run a synthetic simulator node on ``domain_id`` (unless set), discovery on localhost."""
    localhost_ros(domain_id)
    sim = subprocess.Popen(['simulator', '--ros-args', '-p', 'backend:=synthetic'],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        yield os.environ['ROS_DOMAIN_ID']
    finally:
        sim.terminate()
        sim.wait(10)

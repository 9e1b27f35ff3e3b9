"""The ROS 2 stack and the built itrs_msgs work across processes over real DDS."""

import hashlib
import json

from itrs_ros.tools.smoke import smoke_grid_bytes
import pytest

pytestmark = pytest.mark.ros


def test_grid_arrives_intact_and_simulate_answers_across_processes(procs):
    server = procs.start(['smoke_server', '--ros-args', '-p', 'seed:=11'], name='server')
    server.wait_for(r'"ready": true')
    client = procs.start(['smoke_client', '--ros-args', '-p', 'seed:=11', '-p', 'timeout:=30.0'],
                         name='client')
    assert client.wait(timeout=45) == 0, client.output()
    result = json.loads(client.stdout().strip().splitlines()[-1])
    assert result['grid_ok'] and result['simulate_ok'], result
    assert result['sha256'] == hashlib.sha256(smoke_grid_bytes(11)).hexdigest()
    assert server.stop() == 0
    assert 'Traceback' not in server.stderr()


def test_client_detects_a_grid_that_differs(procs):
    # The check must be able to fail: a server with another seed publishes other bytes.
    server = procs.start(['smoke_server', '--ros-args', '-p', 'seed:=12'], name='server')
    server.wait_for(r'"ready": true')
    client = procs.start(['smoke_client', '--ros-args', '-p', 'seed:=11', '-p', 'timeout:=30.0'],
                         name='client')
    assert client.wait(timeout=45) == 1
    result = json.loads(client.stdout().strip().splitlines()[-1])
    assert not result['grid_ok']


def test_grid_reaches_an_in_process_subscriber_late(procs, ros_client):
    # Transient-local durability: a subscriber that joins after the publish still gets it.
    from itrs_msgs.msg import VoxelGrid
    from itrs_ros.nodes.ros_common import latched_qos

    server = procs.start(['smoke_server'], name='server')
    server.wait_for(r'"ready": true')
    got = []
    ros_client.node.create_subscription(VoxelGrid, 'sim/voxel_grid', got.append, latched_qos())
    assert ros_client.spin_until(lambda: bool(got), timeout=20)
    grid = got[0]
    assert (grid.size_x, grid.size_y, grid.size_z) == (64, 64, 64)
    assert bytes(grid.data) == smoke_grid_bytes(7)

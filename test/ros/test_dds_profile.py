"""
What the graph relies on of DDS: the project's Fast DDS profile, and a restart's trace.

config/fastdds_profiles.xml is what scripts/env.sh gives every process of the graph;
``when_restarted`` reads a server's restart from the count of servers in the graph.
"""

import os
from pathlib import Path
import subprocess
import time

import pytest

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parents[2]
PROFILES = ROOT / 'config' / 'fastdds_profiles.xml'


def _profiles_file_after_env_sh(preset: str | None) -> str:
    env = {k: v for k, v in os.environ.items() if k != 'FASTRTPS_DEFAULT_PROFILES_FILE'}
    if preset is not None:
        env['FASTRTPS_DEFAULT_PROFILES_FILE'] = preset
    script = f'. {ROOT}/scripts/env.sh && printf %s "$FASTRTPS_DEFAULT_PROFILES_FILE"'
    return subprocess.run(['bash', '-c', script], env=env, capture_output=True, text=True,
                          timeout=60, check=True).stdout


def test_env_sh_points_fast_dds_at_the_project_profiles_unless_the_user_chose_one():
    assert _profiles_file_after_env_sh(None) == str(PROFILES)
    assert _profiles_file_after_env_sh('/etc/my_profiles.xml') == '/etc/my_profiles.xml'


def _reply_writers(ros_client, service: str, timeout: float = 20.0) -> list:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = ros_client.node.get_publishers_info_by_topic(f'rr/{service}Reply', no_mangle=True)
        if found:
            return found
        time.sleep(0.1)
    raise AssertionError(f'no reply writer of {service} within {timeout} s')


@pytest.mark.timeout(120)
def test_a_server_of_the_graph_takes_the_service_profile_and_the_file_parses(
        procs, ros_client, tmp_path):
    # The profile's own setting (max_blocking_time) is not visible in the graph; a
    # deadline added to a copy is, and shows that the profile reaches the reply writer.
    marked = tmp_path / 'marked.xml'
    marked.write_text(PROFILES.read_text().replace(
        '</reliability>', '</reliability><deadline><period><sec>7</sec><nanosec>0</nanosec>'
                          '</period></deadline>'))
    server = procs.start(['smoke_server'], name='marked',
                         env={'FASTRTPS_DEFAULT_PROFILES_FILE': str(marked)})
    (writer,) = _reply_writers(ros_client, 'sim/simulate')
    assert writer.qos_profile.deadline.nanoseconds == 7 * 10**9
    assert server.stop() == 0

    # The file itself loads without a parser error; a broken copy shows that one is seen.
    broken = tmp_path / 'broken.xml'
    broken.write_text(PROFILES.read_text().replace('<sec>5</sec>', '<sec>5</secs>'))
    for path, errors in ((PROFILES, False), (broken, True)):
        node = procs.start(['smoke_server'], name=f'parse_{path.stem}',
                           env={'FASTRTPS_DEFAULT_PROFILES_FILE': str(path)})
        node.wait_for('"ready": true', timeout=60)
        assert node.stop() == 0
        assert ('XMLPARSER' in node.output()) == errors, node.output()[-2000:]


def _short_lease(tmp_path) -> Path:
    """Return the project's profiles with a 2 s participant lease (Fast DDS's is 20 s)."""
    path = tmp_path / 'short_lease.xml'
    path.write_text(PROFILES.read_text().replace('<profiles>', """<profiles>
    <participant profile_name="short_lease" is_default_profile="true">
      <rtps><builtin><discovery_config>
        <leaseDuration><sec>2</sec><nanosec>0</nanosec></leaseDuration>
        <leaseAnnouncement><sec>0</sec><nanosec>500000000</nanosec></leaseAnnouncement>
      </discovery_config></builtin></rtps>
    </participant>"""))
    return path


@pytest.mark.timeout(120)
def test_a_server_killed_and_started_again_counts_as_restarted_soon_or_late(
        procs, ros_client, tmp_path):
    from itrs_msgs.srv import Simulate
    from itrs_ros.nodes.ros_common import when_restarted

    node = ros_client.node
    client = node.create_client(Simulate, 'sim/simulate')
    short_lease = {'FASTRTPS_DEFAULT_PROFILES_FILE': str(_short_lease(tmp_path))}

    def servers_become(count: int, timeout: float = 15.0) -> None:
        deadline = time.monotonic() + timeout
        while node.count_services(client.srv_name) != count:
            assert time.monotonic() < deadline, f'never {count} servers of {client.srv_name}'
            time.sleep(0.05)

    def restart_seen(restarted, timeout: float = 15.0) -> str:
        # asked every 50 ms, as answer_within asks its give_up
        deadline = time.monotonic() + timeout
        while (reason := restarted()) is None:
            assert time.monotonic() < deadline, 'no restart seen'
            time.sleep(0.05)
        return reason

    def serve(env=None):
        server = procs.start(['smoke_server'], env=env)
        server.wait_for('"ready": true', timeout=60)
        return server

    # Started again after its 2 s lease ran out: the server is gone, then back.
    server = serve(short_lease)
    servers_become(1)
    restarted = when_restarted(node, client)
    server.kill()
    servers_become(0)
    assert restarted() is None       # gone is not restarted: a caller may wait for it
    server = serve(short_lease)
    assert restart_seen(restarted) == 'sim/simulate restarted before it answered'
    server.kill()
    servers_become(0)

    # Started again within its 20 s lease: the dead one is listed beside the new one.
    server = serve()
    servers_become(1)
    restarted = when_restarted(node, client)
    server.kill()
    assert restarted() is None
    serve()
    assert restart_seen(restarted) == 'sim/simulate restarted before it answered'
    assert node.count_services(client.srv_name) == 2

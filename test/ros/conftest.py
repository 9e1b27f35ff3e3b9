import os
from pathlib import Path
import warnings

import pytest
from ros_harness import next_domain_id, ProcessGroup, RosClient

ROOT = Path(__file__).resolve().parents[2]


class StopHangWarning(UserWarning):
    """A process a test left running was slow to stop on SIGINT, or did not stop at all."""


def _ros_available() -> bool:
    return 'AMENT_PREFIX_PATH' in os.environ and (ROOT / 'install' / 'setup.bash').exists()


@pytest.fixture
def domain_id() -> int:
    domain = next_domain_id()
    print(f'ROS_DOMAIN_ID={domain}')     # in a failed test's report: "Captured stdout setup"
    return domain


@pytest.fixture
def procs(tmp_path, domain_id):
    """Start ROS processes for one test; all are killed by process group afterwards."""
    if not _ros_available():
        pytest.fail('ROS environment missing: run the tests with scripts/run_tests.sh')
    group = ProcessGroup(tmp_path, domain_id)
    yield group
    for report in group.close():
        warnings.warn(report, StopHangWarning)


@pytest.fixture
def ros_client(domain_id):
    client = RosClient(domain_id)
    yield client
    client.close()


# Modules whose tests start one node or two, with no timing tighter than seconds: they
# may run on the other worker beside a test of the group.
BESIDE_THE_GROUP = {'test_executables', 'test_parameters', 'test_stop_signals',
                    'test_graph_nodes', 'test_two_hosts', 'test_foundation_smoke',
                    'test_msgs_roundtrip', 'test_dispatch_executor'}


def pytest_collection_modifyitems(items):
    # The suite's workers (scripts/run_tests.sh, --dist loadgroup) take the ROS tests
    # that bring up a graph one at a time, on one worker: two graphs side by side on
    # two cores delayed DDS delivery past what the lifecycle tests allowed. The light
    # ones go to either worker, so that the group, the suite's longest path, is shorter.
    for item in items:
        if item.get_closest_marker('ros') and item.module.__name__ not in BESIDE_THE_GROUP:
            item.add_marker(pytest.mark.xdist_group('ros'))

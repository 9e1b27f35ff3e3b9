import os
from pathlib import Path

import pytest
from ros_harness import next_domain_id, ProcessGroup, RosClient

ROOT = Path(__file__).resolve().parents[2]


def _ros_available() -> bool:
    return 'AMENT_PREFIX_PATH' in os.environ and (ROOT / 'install' / 'setup.bash').exists()


@pytest.fixture
def domain_id() -> int:
    return next_domain_id()


@pytest.fixture
def procs(tmp_path, domain_id):
    """Start ROS processes for one test; all are killed by process group afterwards."""
    if not _ros_available():
        pytest.fail('ROS environment missing: run the tests with scripts/run_tests.sh')
    group = ProcessGroup(tmp_path, domain_id)
    yield group
    group.close()


@pytest.fixture
def ros_client(domain_id):
    client = RosClient(domain_id)
    yield client
    client.close()

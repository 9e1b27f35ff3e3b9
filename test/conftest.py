import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / 'test'))
sys.path.insert(0, str(ROOT))

from ros_harness import ProcessGroup, RosClient, next_domain_id  # noqa: E402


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

"""
itrs_msgs round-trips through rclpy.serialization and through rosbags.

The CDR of the two agrees byte for byte except alignment padding: Fast CDR (rclpy)
leaves padding bytes uninitialised, rosbags writes zeros. Both decoders read either
stream to the same values, and rosbags' re-encoding of rclpy's bytes is its own.
"""

import math

from itrs_ros.nodes.rosbag_types import typestore
import numpy as np
import pytest

pytestmark = pytest.mark.ros


def _populated(cls, seed: int):
    """Build an instance with every field set to a non-default, seed-dependent value."""
    rng = np.random.default_rng(seed)
    msg = cls()
    for name, kind in msg.get_fields_and_field_types().items():
        current = getattr(msg, name)
        if kind == 'std_msgs/Header':
            current.frame_id = f'frame_{seed}'
            current.stamp.sec, current.stamp.nanosec = int(
                rng.integers(1, 2**31)), int(rng.integers(0, 10**9))
        elif kind == 'geometry_msgs/Point':
            current.x, current.y, current.z = rng.normal(size=3).tolist()
        elif kind == 'string':
            setattr(msg, name, f'{name}-{seed}-ü')
        elif kind == 'boolean':
            setattr(msg, name, True)
        elif kind in ('float', 'double'):
            setattr(msg, name, float(np.float32(rng.uniform(-5, 5))))
        elif kind.startswith(('int', 'uint')):
            bits = int(''.join(c for c in kind if c.isdigit()))
            hi = 2 ** (bits - 1) - 1 if kind.startswith('int') else 2 ** bits - 1
            setattr(msg, name, int(rng.integers(0, min(hi, 2**62))))
        elif kind == 'sequence<uint8>':
            setattr(msg, name, rng.integers(0, 3, size=4096, dtype=np.uint8).tobytes())
        elif kind == 'sequence<float>':
            setattr(msg, name, rng.uniform(0, 1, size=65).astype(np.float32).tolist())
        elif kind == 'sequence<uint32>':
            setattr(msg, name, rng.integers(0, 1000, size=3).tolist())
        else:
            raise AssertionError(f'test does not know how to fill {name}: {kind}')
    return msg


def _to_rosbags(msg, store, typename: str):
    """Field by field conversion of an rclpy message to the rosbags dataclass."""
    cls = store.types[typename]
    values = {}
    for name, kind in msg.get_fields_and_field_types().items():
        value = getattr(msg, name)
        if kind == 'std_msgs/Header':
            stamp = store.types['builtin_interfaces/msg/Time'](sec=value.stamp.sec,
                                                               nanosec=value.stamp.nanosec)
            value = store.types['std_msgs/msg/Header'](stamp=stamp, frame_id=value.frame_id)
        elif kind == 'geometry_msgs/Point':
            value = store.types['geometry_msgs/msg/Point'](x=value.x, y=value.y, z=value.z)
        elif kind == 'sequence<uint8>':
            value = np.frombuffer(bytes(value), dtype=np.uint8)
        elif kind == 'sequence<float>':
            value = np.asarray(value, dtype=np.float32)
        elif kind == 'sequence<uint32>':
            value = np.asarray(value, dtype=np.uint32)
        values[name] = value
    return cls(**values)


def _cases():
    from itrs_msgs.msg import Decision, Features, Outcome, VoxelGrid
    from itrs_msgs.srv import Reset, Simulate, TrainStep
    cases = [
        (cls, f'itrs_msgs/msg/{cls.__name__}') for cls in (VoxelGrid, Features, Decision, Outcome)]
    for srv in (Simulate, TrainStep, Reset):
        cases.append((srv.Request, f'itrs_msgs/srv/{srv.__name__}_Request'))
        cases.append((srv.Response, f'itrs_msgs/srv/{srv.__name__}_Response'))
    return cases


@pytest.mark.parametrize('seed', [1, 2])
def test_cdr_bytes_identical_in_rclpy_and_rosbags(seed):
    from rclpy.serialization import deserialize_message, serialize_message
    store = typestore()
    for cls, typename in _cases():
        msg = _populated(cls, seed)
        rclpy_bytes = serialize_message(msg)
        rosbags_bytes = bytes(store.serialize_cdr(_to_rosbags(msg, store, typename), typename))
        assert len(rclpy_bytes) == len(rosbags_bytes), typename
        differing = [i for i, (a, b) in enumerate(zip(rclpy_bytes, rosbags_bytes)) if a != b]
        assert all(rosbags_bytes[i] == 0 for i in differing), typename
        assert len(differing) <= 7 * len(msg.get_fields_and_field_types()), typename
        assert deserialize_message(rclpy_bytes, cls) == msg, typename
        assert deserialize_message(rosbags_bytes, cls) == msg, typename
        back = store.deserialize_cdr(rclpy_bytes, typename)
        assert bytes(store.serialize_cdr(back, typename)) == rosbags_bytes, typename
        for name, kind in msg.get_fields_and_field_types().items():
            if kind == 'sequence<uint8>':
                assert bytes(getattr(back, name)) == bytes(getattr(msg, name))
            elif kind in ('float', 'double'):
                assert math.isclose(getattr(back, name), getattr(msg, name), rel_tol=1e-6)
            elif kind in ('string', 'boolean') or kind.startswith(('int', 'uint')):
                assert getattr(back, name) == getattr(msg, name), (typename, name)


def test_changed_field_changes_the_bytes():
    # Guard against a comparison that cannot fail: one different voxel, different CDR.
    from itrs_msgs.msg import VoxelGrid
    from rclpy.serialization import serialize_message
    msg = _populated(VoxelGrid, 3)
    other = _populated(VoxelGrid, 3)
    data = bytearray(other.data)
    data[100] = (data[100] + 1) % 3
    other.data = bytes(data)
    assert serialize_message(msg) != serialize_message(other)


def test_constants_match_the_documented_codes():
    from itrs_msgs.msg import VoxelGrid
    assert (VoxelGrid.FREE, VoxelGrid.OCCUPIED, VoxelGrid.UNKNOWN) == (0, 1, 2)
    assert VoxelGrid.ENCODING_OCCUPANCY_U8 == 'occupancy_u8'

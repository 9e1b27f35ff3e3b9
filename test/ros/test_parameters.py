"""
Node parameters over the ROS parameter services, as ``ros2 param`` uses them.

A node reads its parameters once, as it starts: a start-up override takes effect, a
change at run time is refused with a reason, and the node goes on with what it read.
A managed node reads its configure-time parameters at each configure: while it is
configured a change is refused with the reason too (test_lifecycle.py sets them while
it is unconfigured).
"""

import pytest

pytestmark = pytest.mark.ros


def _string_value(text):
    from rcl_interfaces.msg import ParameterType, ParameterValue
    return ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=text)


# (executable, which is also the node's name; parameter; start-up value; a valid value
# to set at run time; further arguments)
CASES = [
    ('perception', 'grid_topic', 'sim/other_grid', 'sim/third_grid', []),
    ('trainer', 'features_topic', 'sim/features', 'sim/other', [
        '-p', 'store_path:={tmp}/store.sqlite']),
]
# (managed node; a configure-time parameter; its start-up value; a valid value; arguments)
MANAGED = [
    ('simulator', 'backend', 'synthetic', 'trailer', []),
    ('trainer', 'sample_rule', 'one', 'kept', ['-p', 'store_path:={tmp}/store.sqlite']),
    ('decision', 'policy_path', '{tmp}/a.json', '{tmp}/b.json', []),
    ('episode_recorder', 'bag_path', '{tmp}/bag_a', '{tmp}/bag_b', []),
]


@pytest.mark.parametrize('node, name, start, later, args', CASES)
def test_a_parameter_set_at_run_time_is_refused_and_the_start_up_value_stays(
        procs, ros_client, tmp_path, node, name, start, later, args):
    from rcl_interfaces.msg import Parameter
    from rcl_interfaces.srv import DescribeParameters, GetParameters, SetParameters

    args = [a.format(tmp=tmp_path) for a in args]
    proc = procs.start([node, '--ros-args', '-p', f'{name}:={start}', *args], name=node)
    proc.wait_for('ready', timeout=90)

    got = ros_client.request(GetParameters, f'/{node}/get_parameters',
                             GetParameters.Request(names=[name]))
    assert [v.string_value for v in got.values] == [start]
    described = ros_client.request(DescribeParameters, f'/{node}/describe_parameters',
                                   DescribeParameters.Request(names=[name]))
    assert described.descriptors[0].read_only
    assert described.descriptors[0].description

    answer = ros_client.request(SetParameters, f'/{node}/set_parameters',
                                SetParameters.Request(parameters=[
                                    Parameter(name=name, value=_string_value(later))]))
    assert not answer.results[0].successful
    assert 'read-only' in answer.results[0].reason and name in answer.results[0].reason

    got = ros_client.request(GetParameters, f'/{node}/get_parameters',
                             GetParameters.Request(names=[name]))
    assert [v.string_value for v in got.values] == [start]
    assert proc.proc.poll() is None


@pytest.mark.parametrize('node, name, start, later, args', MANAGED)
def test_a_configure_time_parameter_is_refused_while_the_node_is_configured(
        procs, ros_client, tmp_path, node, name, start, later, args):
    from rcl_interfaces.msg import Parameter
    from rcl_interfaces.srv import DescribeParameters, GetParameters, SetParameters

    start, later = start.format(tmp=tmp_path), later.format(tmp=tmp_path)
    args = [a.format(tmp=tmp_path) for a in args]
    proc = procs.start([node, '--ros-args', '-p', f'{name}:={start}', *args], name=node)
    proc.wait_for('ready', 90)
    described = ros_client.request(DescribeParameters, f'/{node}/describe_parameters',
                                   DescribeParameters.Request(names=[name]))
    assert not described.descriptors[0].read_only and described.descriptors[0].description
    answer = ros_client.request(SetParameters, f'/{node}/set_parameters',
                                SetParameters.Request(parameters=[
                                    Parameter(name=name, value=_string_value(later))]))
    assert not answer.results[0].successful
    reason = answer.results[0].reason
    assert name in reason and 'read at configure' in reason and 'active' in reason, reason
    got = ros_client.request(GetParameters, f'/{node}/get_parameters',
                             GetParameters.Request(names=[name]))
    assert [v.string_value for v in got.values] == [start]
    assert proc.proc.poll() is None

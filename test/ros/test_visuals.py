"""The visual topics' geometry (no ROS), and their publisher that builds nothing unheard."""

from itrs_ros.core import perception
from itrs_ros.nodes.visual_geometry import (action_shapes, depth_pixels, ehcpbu_prism,
                                            occupied_points)
import numpy as np
import pytest


def test_occupied_points_are_the_occupied_voxel_centres():
    occ = np.zeros((4, 5, 6), dtype=np.uint8)
    occ[1, 2, 3] = perception.OCCUPIED
    occ[3, 4, 5] = perception.OCCUPIED
    occ[0, 0, 0] = perception.UNKNOWN
    pts = occupied_points(occ, 0.1, (1.0, 2.0, 3.0))
    assert pts.dtype == np.float32 and pts.shape == (2, 3)
    assert np.allclose(pts, [[1.15, 2.25, 3.35], [1.35, 2.45, 3.55]])
    with pytest.raises(ValueError):
        occupied_points(occ[0], 0.1, (0, 0, 0))


def test_depth_pixels_keep_the_feature_order_and_reject_a_wrong_size():
    img = depth_pixels(list(range(64)), 8, 8)
    assert img[0, 7] == 7 and img[7, 0] == 56
    with pytest.raises(ValueError, match='63 values'):
        depth_pixels(list(range(63)), 8, 8)


def test_prism_sits_behind_the_pick_surface():
    prism = ehcpbu_prism((1.0, 2.0, 1.5))
    assert prism.centre == pytest.approx((1.0, 2.0 + perception.GRAB_DEPTH / 2, 1.5))
    assert prism.size == pytest.approx((perception.PLUNGER_WIDTH, perception.GRAB_DEPTH,
                                        perception.PLUNGER_HEIGHT))


def test_action_shapes_draw_pick_sweep_and_unknown_actions():
    pick = action_shapes('pick', 3, (1.2, 2.0, 1.0), True)
    assert [s.kind for s in pick] == ['sphere', 'cube', 'text']
    assert pick[-1].text == 'pick (leaf 3)'
    sweep = action_shapes('sweep_long', 1, (1.2, 2.0, 1.0), True)
    zone = sweep[0]
    assert zone.kind == 'cube' and zone.size[1] == pytest.approx(1.6)
    assert zone.centre[1] - zone.size[1] / 2 == pytest.approx(2.0)      # from the front layer
    assert [s.kind for s in action_shapes('action_2', 0, (0, 0, 0), False)] == ['text']
    assert [s.kind for s in action_shapes('pick', 0, (0, 0, 0), False)] == ['text']


@pytest.mark.ros
def test_visual_topic_builds_only_for_a_listener_and_serves_a_late_one(domain_id):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import String

    from itrs_ros.nodes.ros_common import latched_qos
    from itrs_ros.nodes.visuals import VisualTopic

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id,
               signal_handler_options=rclpy.SignalHandlerOptions.NO)
    try:
        node = rclpy.create_node('visual_topic_test', context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        built = []

        def build(text):
            built.append(text)
            return String(data=text)

        topic = VisualTopic(node, String, 'visual_test', latched_qos())
        topic.offer(1, lambda: build('one'))
        topic.offer(2, lambda: build('two'))
        assert built == []                           # no listener: nothing built
        got = []
        node.create_subscription(String, 'visual_test', lambda m: got.append(m.data),
                                 latched_qos())
        for _ in range(200):
            executor.spin_once(timeout_sec=0.02)
            if got:
                break
        assert got == ['two'] and built == ['two']   # the late listener gets the current state
        topic.offer(3, lambda: build('three'))
        for _ in range(200):
            executor.spin_once(timeout_sec=0.02)
            if len(got) == 2:
                break
        assert got == ['two', 'three']
        executor.shutdown()
        node.destroy_node()
    finally:
        context.try_shutdown()

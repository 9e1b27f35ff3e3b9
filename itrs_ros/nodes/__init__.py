"""
The rclpy layer: one thin node per role over ``itrs_ros.core``.

``node_main`` (process entry, signals, executors), ``ros_common`` (QoS profiles and
parameter declaration), ``simulator_client`` (the Simulator contract over DDS),
``backends`` (simulator backends by name), ``bag_writer`` and ``rosbag_types``
(episode bags), and the nodes: ``simulator_node``, ``perception_node``,
``trainer_node``, ``decision_node``, ``recorder_node``; ``managed`` (what the managed
nodes share) and ``lifecycle_manager`` with ``lifecycle_plan`` (bringing them up and
down together).
"""

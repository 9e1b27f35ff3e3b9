"""
ITRS: Iterative Training with Rejection Sampling for a truck-unloading robot.

Three floors, arrows pointing down only:

- ``itrs_ros.core``: the algorithms, no ROS imports (simulator contract, bandits, tree,
  binarisers, store, policy, perception, synthetic problem, the ITRS loop);
- ``sim_bridge`` (a sibling package): the PyBullet trailer simulator, on ``core`` only;
- ``itrs_ros.nodes``: the rclpy nodes, their QoS and parameter helpers, the simulator
  client over DDS, and the backends registry (the one module that sees both ``core``
  and ``sim_bridge``);
- ``itrs_ros.tools``: bring-up, CLI, main job, smoke pair, bag reading and import.
"""

__version__ = '0.1.0'

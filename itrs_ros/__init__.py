"""ITRS: Iterative Training with Rejection Sampling for a truck-unloading robot.

The algorithm modules (bandits, tree, encoder, store, itrs, synthetic, perception) import
no ROS package; the node modules (``*_node``) are thin rclpy wrappers around them.
"""

__version__ = '0.1.0'

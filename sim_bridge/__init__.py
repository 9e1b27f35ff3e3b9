"""
sim_bridge: a fast, deterministic, perceivable PyBullet trailer-unloading simulator.

Modules: ``trailer`` (seeded generator, ``TrailerConfig``), ``world`` (PyBullet world,
state capture and exact rebuild), ``actions`` (PICK / SWEEP by name), ``outcome``
(reward formula), ``voxels`` (sensor model), ``snapshot`` (state specs as JSON),
``trailer_sim`` (``TrailerSimulator``), ``replay`` (``ReplaySimulator`` over a recorded
``OracleTable``), ``random_table`` (synthetic tables for tests), ``oracle`` (recording
oracle episodes). Depends on ``itrs_ros.core`` only, and imports no ROS package; the
ROS node serving it is ``itrs_ros.nodes.simulator_node``.
"""

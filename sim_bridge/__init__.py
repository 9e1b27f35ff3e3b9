"""sim_bridge: a fast, deterministic, perceivable PyBullet trailer-unloading simulator.

Modules: ``trailer`` (seeded generator, ``TrailerConfig``), ``world`` (PyBullet world,
state capture and exact rebuild), ``actions`` (PICK / SWEEP by name), ``outcome``
(reward formula), ``voxels`` (sensor model), ``trailer_sim`` (``TrailerSimulator``),
``replay`` (``ReplaySimulator`` over a recorded ``OracleTable``), ``oracle`` (recording
oracle episodes). No ROS imports here; the ROS node is ``sim_bridge.node``.
"""

# The default node graph: the PyBullet trailer, perception, the ITRS trainer, the
# decision node and the episode recorder. A ROS 2 params file: every node reads its own
# section (`<node>: ros__parameters:`); itrs_bringup reads `itrs_bringup`.
#   itrs_bringup config/graph.yaml            (here)
#   ros2 run itrs_ros simulator --ros-args --params-file config/graph.yaml   (a Jazzy install)
itrs_bringup:
  ros__parameters:
    nodes: [simulator, perception, trainer, decision]
    # a simulator that crashes is restarted (at most 3 times) instead of stopping the
    # graph, and the training goes on where it was (README, "A pool of simulators")
    respawn: [simulator]

simulator:
  ros__parameters:
    backend: trailer
    seed: 1
    n_boxes: 150
    # the standard dataset's problem: PICK and SWEEP at two settings each, on trailers
    # whose front has partly collapsed onto the floor
    actions: [pick, pick_low, sweep, sweep_long]
    voxel_size: 0.05
    trailer_depth: 8.0
    fallen_fraction: 0.2
    fallen_max: 24
    fallen_zone: 1.6
    fallen_stacked: 0.3

perception:
  ros__parameters:
    grid_topic: sim/voxel_grid
    features_topic: perception/features

trainer:
  ros__parameters:
    # the action set is the simulator's (above); the trainer asks it
    features_topic: perception/features
    store_path: runs/main/itrs_store.sqlite
    policy_path: runs/main/policy.json
    # the paper's (epsilon, delta) for the trailer (section VII), with the default levers
    # beyond it (docs/results.md): one physics run per state (the leaf's least sampled
    # action among those the reward model cannot rule out as best; a rejected state
    # commits such an action too), annealed stages after every leaf is resolved, leaf
    # statistics refitted between full retrains, a tree that decides on D with its
    # missing rewards filled in by ridge regression (each state fitted as seen and
    # mirrored left to right), and binary features read off that ridge reward model;
    # the policy a run ends with decides on that model's predictions alone, with a
    # prior shared by each depth-map row and the actions coupled
    epsilon: 0.45
    delta: 0.45
    sample_rule: plausible_leaf
    transition: plausible
    plausible_width: 2.0
    anneal: 0.7
    retrain_growth: 0.05
    impute: ridge
    binariser: reward_bits
    reward_bits_levels: 1
    ridge_lam: 10.0
    ridge_mirror: true
    policy_row_prior: 10.0
    policy_coupling: 0.95
    policy_observed_weight: 0.0
    lam: 0.005
    max_depth: 3
    seed: 0
    simulate_timeout: 300.0
    retries: 2

decision:
  ros__parameters:
    policy_path: runs/main/policy.json
    # an unload episode does not commit again an action that unloaded nothing (a sweep
    # of a clear floor) until a box is unloaded
    avoid_idle_repeats: true
    features_topic: perception/features
    max_episode_steps: 250
    simulate_timeout: 300.0

episode_recorder:
  ros__parameters:
    storage: mcap

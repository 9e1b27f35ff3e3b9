"""
The ROS-free core: every algorithm of ITRS as plain Python + numpy.

Torch is used only in ``encoder``; everything is tested and benchmarked without a
middleware.

``simulator`` (the contract every backend meets), ``bandits`` (Algorithms 1-3),
``tree`` (the optimal sparse tree), ``binarisers`` and ``encoder`` (the map Psi),
``store`` (the durable dataset D), ``policy`` (a trained tree for online decisions),
``perception`` and ``grid_check`` (voxel grid to features), ``synthetic`` (the
paper's synthetic problem), ``itrs`` (Algorithm 4: config, trainer, evaluation).
"""

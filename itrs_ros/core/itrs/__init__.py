"""
Iterative Training with Rejection Sampling (Algorithm 4) and the paper's baselines.

``config`` (ITRSConfig), ``trainer`` (the loop), ``evaluation`` (held-out scoring and
method comparisons). No ROS imports.
"""

from itrs_ros.core.itrs.config import ITRSConfig, METHODS, TRANSITIONS
from itrs_ros.core.itrs.evaluation import (compare_methods, evaluate, Evaluation, learning_curve,
                                           MethodRun, simulations_to_reach)
from itrs_ros.core.itrs.trainer import (BudgetSpent, Counters, episode_seed, IterationRecord,
                                        new_binariser, policy_config, remaining_leaves,
                                        Report, train_model, TrainedModel, Trainer)
from itrs_ros.core.simulator import Outcome, Simulator


__all__ = ['Simulator', 'Outcome', 'ITRSConfig', 'Trainer', 'TrainedModel', 'Counters',
           'IterationRecord', 'Report', 'Evaluation', 'evaluate', 'remaining_leaves',
           'train_model', 'new_binariser', 'METHODS', 'TRANSITIONS', 'learning_curve',
           'simulations_to_reach', 'compare_methods', 'MethodRun', 'episode_seed',
           'BudgetSpent', 'policy_config']

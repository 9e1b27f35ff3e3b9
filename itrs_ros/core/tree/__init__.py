"""
Optimal sparse decision trees for reward-sensitive classification with missing rewards.

``model`` (the Tree and ``fit``, which falls back to the numpy search when the compiled
kernel is missing), ``search`` (the exact search), ``native`` (loads the compiled search
kernel). No ROS imports.
"""

from itrs_ros.core.tree.model import argmax_labels, CRITERIA, fit, FORMAT_VERSION, Tree
from itrs_ros.core.tree.search import MISCLASSIFICATION, REWARD

__all__ = ['CRITERIA', 'FORMAT_VERSION', 'MISCLASSIFICATION', 'REWARD', 'Tree',
           'argmax_labels', 'fit']

"""The policy's decision, and the actions an unload episode asks it to avoid."""

import numpy as np


def _one_leaf_policy(R):
    from itrs_ros.core.binarisers import IdentityBinariser
    from itrs_ros.core.policy import Policy
    from itrs_ros.core.tree import fit
    X = np.zeros((len(R), 2))
    binariser = IdentityBinariser().fit(X)
    tree = fit(binariser.encode(X), np.asarray(R, dtype=float), lam=0.01, max_depth=0)
    return Policy(tree, binariser, ('pick', 'pick_low', 'sweep', 'sweep_long'), t=len(R),
                  epsilon=0.45, delta=0.45)


def test_an_avoided_action_gives_way_to_the_leafs_best_observed_other():
    rows = [[0.5, 0.3, 0.8, np.nan], [0.7, 0.3, 0.9, np.nan], [0.6, 0.4, 0.7, np.nan]]
    policy = _one_leaf_policy(rows)
    x = np.zeros(2)
    assert policy.decide(x).action_name == 'sweep'
    assert not policy.decide(x, avoid={0}).overridden   # the tree's action is not avoided
    taken = policy.decide(x, avoid={2})
    assert taken.action_name == 'pick' and taken.overridden
    assert taken.leaf == policy.decide(x).leaf
    assert taken.expected_reward == np.mean([0.5, 0.7, 0.6])
    # never-observed actions come last; with every action avoided the tree's stands
    assert policy.decide(x, avoid={0, 1, 2}).action_name == 'sweep_long'
    every = policy.decide(x, avoid=range(4))
    assert every.action_name == 'sweep' and not every.overridden

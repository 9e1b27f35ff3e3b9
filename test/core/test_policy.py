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


def _variants_of(text: str):
    """Policy files that are not policies: each with what the error must say."""
    import json

    data = json.loads(text)
    yield '[1, 2]', 'holds a JSON list, not an object'
    yield 'null', 'holds a JSON NoneType'
    yield json.dumps({**data, 'tree': 5}), 'is malformed'
    yield json.dumps({k: v for k, v in data.items() if k != 'binariser'}), 'is malformed'
    yield json.dumps({**data, 'binariser': {**data['binariser'], 'blob': '#'}}), 'is malformed'
    # a module of Python's own whose import prints: naming it must not import it
    yield json.dumps({**data, 'binariser': {'class': 'this:s', 'blob': ''}}), \
        "binariser class 'this:s' is not one of"


def test_a_file_that_is_no_policy_is_refused_with_the_reason_and_runs_nothing(tmp_path):
    import subprocess
    import sys

    from itrs_ros.core.policy import Policy

    path = tmp_path / 'policy.json'
    _one_leaf_policy([[0.5, 0.3, 0.8, 0.1]]).save_atomic(path)
    good = path.read_text()
    assert Policy.load(path).action_names == ('pick', 'pick_low', 'sweep', 'sweep_long')
    check = ('import sys\n'
             'from itrs_ros.core.policy import Policy\n'
             'try:\n'
             '    Policy.load(sys.argv[1])\n'
             'except ValueError as exc:\n'
             "    print('refused:', exc)\n"
             "print('imported this' if 'this' in sys.modules else 'nothing imported')\n")
    for text, said in _variants_of(good):
        path.write_text(text)
        out = subprocess.run([sys.executable, '-c', check, str(path)], capture_output=True,
                             text=True, timeout=120)
        assert out.returncode == 0, out.stderr[-2000:]
        lines = out.stdout.splitlines()
        assert lines[-2].startswith('refused:') and said in lines[-2], out.stdout[-2000:]
        assert lines[-1] == 'nothing imported', out.stdout[-2000:]

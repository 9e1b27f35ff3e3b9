"""Tests for itrs_ros.core.tree: optimality against brute force and pystreed, API behaviour."""

from __future__ import annotations

import itertools
import json
import math
import os
from pathlib import Path
import shutil
import subprocess
import sys
import time

from itrs_ros.core.tree import fit, Tree
from itrs_ros.core.tree import model as tree_mod
import numpy as np
import pytest


# ----------------------------------------------------------------- brute force

def _leaf_score(R: np.ndarray, rows: np.ndarray, criterion: str) -> float:
    """
    Score one leaf, straight from the definitions.

    n_l * best observed mean (reward), or the number of its labelled samples that
    disagree with the majority label.
    """
    sub = R[rows]
    if criterion == 'reward':
        best = None
        for a in range(R.shape[1]):
            col = sub[:, a]
            obs = col[~np.isnan(col)]
            if obs.size and (best is None or obs.mean() > best):
                best = obs.mean()
        return len(rows) * (0.0 if best is None else best)
    labels = []
    for r in sub:
        if (~np.isnan(r)).any():
            labels.append(int(np.nanargmax(r)))
    if not labels:
        return 0.0
    return float(len(labels) - max(labels.count(k) for k in set(labels)))


def _partitions(X: np.ndarray, rows: tuple, depth: int):
    """Every tree of depth <= depth on these rows, as its list of leaf row sets."""
    yield [rows]
    if depth == 0:
        return
    for f in range(X.shape[1]):
        r1 = tuple(i for i in rows if X[i, f])
        r0 = tuple(i for i in rows if not X[i, f])
        if not r0 or not r1:
            continue
        left = list(_partitions(X, r0, depth - 1))
        right = list(_partitions(X, r1, depth - 1))
        for p0, p1 in itertools.product(left, right):
            yield p0 + p1


def brute_force(X: np.ndarray, R: np.ndarray, lam: float, depth: int,
                criterion: str = 'reward') -> float:
    """Minimum objective over an explicit enumeration of every tree of depth <= depth."""
    N = X.shape[0]
    cache: dict = {}
    n_lab = int((~np.isnan(R)).any(axis=1).sum())
    best = math.inf
    for part in _partitions(X, tuple(range(N)), depth):
        total = 0.0
        for leaf in part:
            if leaf not in cache:
                cache[leaf] = _leaf_score(R, np.array(leaf), criterion)
            total += cache[leaf]
        if criterion == 'reward':
            obj = 1.0 - total / N + lam * len(part)
        else:
            obj = (total / n_lab if n_lab else 0.0) + lam * len(part)
        best = min(best, obj)
    return best


def random_instance(rng: np.random.Generator, N: int, m: int, n: int, p_obs: float):
    X = rng.integers(0, 2, size=(N, m))
    R = rng.random((N, n))
    R[rng.random((N, n)) > p_obs] = np.nan
    return X, R


# ---------------------------------------------------------------------- tests

ENGINES = ['native', 'numpy']


@pytest.fixture(scope='module', autouse=True)
def _native_core_loads() -> None:
    # Built with the package (scripts/bootstrap.sh); the tests never build it themselves.
    from itrs_ros.core.tree import native
    assert native.load() is not None, native.load_error()


@pytest.mark.parametrize('engine', ENGINES)
@pytest.mark.parametrize('seed', range(12))
def test_fit_matches_brute_force_with_missing_rewards(seed: int, engine: str) -> None:
    rng = np.random.default_rng(seed)
    m = 4 if seed % 2 else 5
    depth = 3 if m == 4 else 2
    N = int(rng.integers(8, 22))
    X, R = random_instance(rng, N, m, int(rng.integers(2, 4)), 0.6)
    if seed % 3 == 0:
        R[rng.integers(0, N)] = np.nan       # a row with nothing observed
    if seed % 4 == 1:
        R *= 0.5                             # rewards well below 1: the bound is not trivial
    for lam in (0.0, 0.01, 0.05, 0.3):
        t = fit(X, R, lam, depth, engine=engine)
        assert t.optimal
        best = brute_force(X, R, lam, depth)
        assert t.objective == pytest.approx(best, abs=1e-12)
        # The per-sample bound behind every pruning rule holds with missing rewards.
        assert tree_mod._trivial_lower_bound(R, 0, lam) <= best + 1e-12
        assert t.lower_bound == t.objective
        assert t.depth <= depth
    # lam large enough forces the single leaf
    assert fit(X, R, 1.0, depth, engine=engine).n_leaves == 1


@pytest.mark.parametrize('engine', ENGINES)
@pytest.mark.parametrize('seed', range(6))
def test_misclassification_criterion_matches_brute_force(seed: int, engine: str) -> None:
    rng = np.random.default_rng(100 + seed)
    X, R = random_instance(rng, int(rng.integers(10, 20)), 4, 3, 0.5)
    for lam in (0.0, 0.02, 0.2):
        for depth in (1, 3):
            t = fit(X, R, lam, depth, criterion='misclassification', engine=engine)
            assert t.objective == pytest.approx(
                brute_force(X, R, lam, depth, 'misclassification'), abs=1e-12)


@pytest.mark.parametrize('p_obs', [0.6, 1.0])
@pytest.mark.parametrize('seed', range(8))
def test_native_core_matches_numpy_reference_at_depth_4_and_5(seed: int, p_obs: float) -> None:
    # Depth 4 runs the quadrant kernel, depth 5 the recursion above it; the numpy
    # reference is the plain recursion checked against brute force above. Full
    # rewards take the compact statistic layout of the compiled core.
    rng = np.random.default_rng(300 + seed)
    m = int(rng.integers(5, 9))
    X, R = random_instance(rng, int(rng.integers(40, 160)), m, int(rng.integers(1, 4)), p_obs)
    if seed % 2:
        X[:, 0] = X[:, 1]                       # duplicate and constant features
        X[:, 2] = 1
    depth = 5 if seed % 4 == 3 else 4
    for lam in (0.0, 0.004, 0.03):
        for criterion in ('reward', 'misclassification'):
            a = fit(X, R, lam, depth, criterion=criterion, engine='native')
            b = fit(X, R, lam, depth, criterion=criterion, engine='numpy')
            assert a.optimal and b.optimal
            assert a.objective == pytest.approx(b.objective, abs=1e-12), (lam, criterion)


def test_native_core_matches_brute_force_at_depth_4() -> None:
    rng = np.random.default_rng(11)
    X, R = random_instance(rng, 14, 4, 2, 0.6)
    for lam in (0.0, 0.02):
        assert fit(X, R, lam, 4).objective == pytest.approx(brute_force(X, R, lam, 4), abs=1e-12)


@pytest.mark.parametrize('seed,depth', [(0, 2), (1, 3), (2, 3), (3, 4)])
def test_fit_matches_pystreed_cost_sensitive_on_full_rewards(seed: int, depth: int) -> None:
    streed = pytest.importorskip('pystreed')
    rng = np.random.default_rng(200 + seed)
    X, R = random_instance(rng, 300, 8, 2 + seed % 2, 1.0)
    clf = streed.STreeDInstanceCostSensitiveClassifier(max_depth=depth)
    clf.fit(X, 1.0 - R)
    theirs = 1.0 - R[np.arange(len(R)), clf.predict(X)].mean()
    ours = fit(X, R, 0.0, depth)
    assert ours.optimal
    assert ours.objective == pytest.approx(theirs, abs=1e-9)


@pytest.mark.parametrize('engine', ENGINES)
def test_time_limit_returns_best_found_with_valid_lower_bound(engine: str) -> None:
    rng = np.random.default_rng(7)
    X, R = random_instance(rng, 600, 14, 3, 0.7)
    optimum = fit(X, R, 0.0, 6, engine='native')      # about a second unbounded
    assert optimum.optimal
    start = time.monotonic()
    t = fit(X, R, 0.0, 6, time_limit=0.02, engine=engine)
    assert time.monotonic() - start < 2.0
    assert not t.optimal
    assert t.lower_bound <= optimum.objective + 1e-12
    assert t.lower_bound <= t.objective
    assert t.objective >= optimum.objective - 1e-12
    # The returned tree is a real tree whose objective is its own.
    assert t.objective == pytest.approx(t.refit_leaves(X, R).objective, abs=1e-12)
    assert t.depth <= 6


def test_time_limit_inside_the_depth4_kernel_keeps_a_valid_bound() -> None:
    # Depth 4 with many features: the deadline falls inside the quadrant kernel, whose
    # bound mixes exactly solved root splits with per-sample bounds for the rest.
    rng = np.random.default_rng(12)
    X, R = random_instance(rng, 4000, 48, 2, 0.7)
    optimum = fit(X, R, 0.0, 4)
    t = fit(X, R, 0.0, 4, time_limit=0.02)
    assert not t.optimal
    assert t.lower_bound <= optimum.objective + 1e-12 <= t.objective + 2e-12


def test_time_limit_large_enough_is_optimal() -> None:
    rng = np.random.default_rng(8)
    X, R = random_instance(rng, 60, 5, 2, 0.7)
    a = fit(X, R, 0.01, 3, time_limit=60.0)
    b = fit(X, R, 0.01, 3)
    assert a.optimal and a.objective == pytest.approx(b.objective, abs=1e-12)


def test_predict_apply_and_leaf_information_agree_with_training_data() -> None:
    rng = np.random.default_rng(3)
    X, R = random_instance(rng, 200, 6, 3, 0.7)
    t = fit(X, R, 0.005, 3)
    leaf = t.apply(X)
    assert leaf.min() >= 0 and leaf.max() == t.n_leaves - 1
    actions = {lid: a for lid, _, _, a in t.leaves()}
    assert np.array_equal(t.predict(X), np.array([actions[i] for i in leaf]))
    value = 0.0
    for lid in range(t.n_leaves):
        rows = np.nonzero(leaf == lid)[0]
        lid2, counts, means = t.leaf_information(X[rows[0]])
        assert lid2 == lid
        obs = ~np.isnan(R[rows])
        assert np.array_equal(counts, obs.sum(axis=0))
        with np.errstate(invalid='ignore'):
            expect = np.nanmean(np.where(obs, R[rows], np.nan), axis=0)
        assert np.allclose(means, expect, equal_nan=True)
        a = actions[lid]
        assert counts[a] > 0 and means[a] == np.nanmax(means)
        value += len(rows) * means[a]
    assert t.value == pytest.approx(value / len(X), abs=1e-12)
    assert t.objective == pytest.approx(1 - t.value + 0.005 * t.n_leaves, abs=1e-12)


def test_leaf_without_observations_has_value_zero_and_action_zero() -> None:
    X = np.array([[0], [0], [1], [1]])
    R = np.array([[0.2, 0.9], [0.1, 0.8], [np.nan, np.nan], [np.nan, np.nan]])
    t = fit(X, R, 0.0, 1)
    # Splitting: leaf x=0 scores 2 * 0.85, leaf x=1 scores 0; no split: 4 * 0.85.
    assert t.n_leaves == 1 and t.value == pytest.approx(0.85)
    forced = Tree.from_json(t.to_json())
    assert forced.predict(X).tolist() == [1, 1, 1, 1]
    t2 = fit(np.array([[0], [1]]), np.array([[0.5, 0.7], [np.nan, np.nan]]), 0.0, 1)
    assert t2.value == pytest.approx(0.7)


def test_split_that_lowers_value_is_not_taken() -> None:
    # The missing-reward objective: the parent beats its children, so the leaf must win.
    X = np.array([[1]] * 10 + [[0]] * 10)
    R = np.full((20, 2), np.nan)
    R[:10, 0] = 1.0
    R[10, 0] = 0.0
    R[10:, 1] = 0.0
    t = fit(X, R, 0.0, 2)
    assert t.n_leaves == 1
    assert t.value == pytest.approx(10 / 11)


def test_per_sample_bound_allows_leaf_extrapolation() -> None:
    # 10 samples observe only action 0 (reward 1), 10 only action 1 (reward 0): the
    # leaf credits all 20 with mean 1 for action 0, above the sum of the observed
    # maxima (10). The bound must not exclude that value.
    X = np.array([[0], [1]] * 10)
    R = np.full((20, 2), np.nan)
    R[:10, 0] = 1.0
    R[10:, 1] = 0.0
    t = fit(X, R, 0.0, 1)
    assert t.value == pytest.approx(1.0)
    assert tree_mod._trivial_lower_bound(R, 0, 0.0) <= t.objective + 1e-12


def test_json_round_trip_is_identical(tmp_path) -> None:
    rng = np.random.default_rng(4)
    X, R = random_instance(rng, 150, 6, 3, 0.6)
    t = fit(X, R, 0.01, 3)
    text = t.to_json()
    back = Tree.from_json(text)
    assert back.to_json() == text
    assert back == t and back is not t
    assert np.array_equal(back.predict(X), t.predict(X))
    path = tmp_path / 'tree.json'
    t.save(path)
    loaded = Tree.load(path)
    assert loaded.to_json() == text
    assert (
        loaded.objective, loaded.optimal, loaded.n_leaves) == (t.objective, t.optimal, t.n_leaves)


def test_load_rejects_unknown_format_version() -> None:
    t = fit(np.array([[0], [1]]), np.array([[0.1, 0.2], [0.3, 0.4]]), 0.0, 1)
    d = json.loads(t.to_json())
    d['format_version'] = 999
    with pytest.raises(ValueError, match='format_version'):
        Tree.from_json(json.dumps(d))
    d['format_version'] = tree_mod.FORMAT_VERSION
    del d['tree']
    with pytest.raises(ValueError, match='malformed'):
        Tree.from_json(json.dumps(d))
    with pytest.raises(ValueError, match='JSON'):
        Tree.from_json('{not json')


def test_text_and_dot_are_well_formed() -> None:
    rng = np.random.default_rng(5)
    X, R = random_instance(rng, 100, 5, 2, 0.8)
    t = fit(X, R, 0.0, 2)
    text = t.to_text()
    assert text.count('leaf ') == t.n_leaves
    dot = t.to_dot()
    assert dot.startswith('digraph') and dot.rstrip().endswith('}')
    assert dot.count('{') == dot.count('}')
    assert dot.count('->') == 2 * (t.n_leaves - 1)
    assert dot.count('shape=box') == t.n_leaves


def test_refit_leaves_keeps_structure_and_recomputes_statistics() -> None:
    rng = np.random.default_rng(6)
    X, R = random_instance(rng, 120, 5, 2, 0.7)
    t = fit(X, R, 0.0, 2)
    X2, R2 = random_instance(rng, 80, 5, 2, 0.7)
    t2 = t.refit_leaves(X2, R2)
    assert t2.n_leaves == t.n_leaves and t2.depth == t.depth
    assert np.array_equal(t2.apply(X2), t.apply(X2))
    lid, counts, _ = t2.leaf_information(X2[0])
    same = t2.apply(X2) == lid
    assert np.array_equal(counts, (~np.isnan(R2[same])).sum(axis=0))
    assert not t2.optimal and t2.lower_bound <= t2.objective


@pytest.mark.parametrize('kwargs,name', [
    ({'X': [[0, 2]], 'R': [[0.5]]}, 'X'),
    ({'X': [[0, 1]], 'R': [[0.5], [0.5]]}, 'R'),
    ({'X': [[0, 1]], 'R': [[1.5]]}, 'R'),
    ({'X': [[0, 1]], 'R': [[-0.1]]}, 'R'),
    ({'X': [0, 1], 'R': [[0.5]]}, 'X'),
    ({'X': [[0, 1]], 'R': [[0.5]], 'lam': -0.1}, 'lam'),
    ({'X': [[0, 1]], 'R': [[0.5]], 'max_depth': -1}, 'max_depth'),
    ({'X': [[0, 1]], 'R': [[0.5]], 'time_limit': math.inf}, 'time_limit'),
    ({'X': [[0, 1]], 'R': [[0.5]], 'time_limit': math.nan}, 'time_limit'),
    ({'X': [[0, 1]], 'R': [[0.5]], 'criterion': 'gini'}, 'criterion'),
])
def test_rejects_bad_arguments_naming_them(kwargs: dict, name: str) -> None:
    args = {'lam': 0.0, 'max_depth': 2}
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        fit(**args)


@pytest.mark.parametrize('engine', ENGINES)
def test_no_features_gives_a_single_leaf(engine: str) -> None:
    R = np.array([[0.2, 0.6], [0.4, np.nan], [np.nan, 0.8]])
    t = fit(np.zeros((3, 0)), R, 0.0, 3, engine=engine)
    assert t.n_leaves == 1 and t.optimal
    assert t.value == pytest.approx(0.7)          # action 1: mean 0.7 over all 3 samples


def test_accepts_bool_and_float_features() -> None:
    rng = np.random.default_rng(9)
    X, R = random_instance(rng, 50, 4, 2, 0.8)
    a = fit(X.astype(bool), R, 0.01, 2)
    b = fit(X.astype(np.float32), R, 0.01, 2)
    assert a.objective == b.objective


# ------------------------------------------------- the compiled core, as built by setup.py

ROOT = Path(__file__).resolve().parents[2]
NATIVE_REL = Path('itrs_ros/core/tree/_native')


def _copy_sources(dest: Path) -> Path:
    """Copy what setup.py builds from into dest, without any compiled library."""
    ignore = shutil.ignore_patterns('__pycache__', '*.so', '*.tmp', '*.egg-info')
    for name in ('setup.py', 'setup.cfg', 'package.xml'):
        shutil.copy2(ROOT / name, dest / name)
    for name in ('itrs_ros', 'sim_bridge', 'resource', 'config', 'launch'):
        if (ROOT / name).exists():
            shutil.copytree(ROOT / name, dest / name, ignore=ignore)
    return dest


def _files(root: Path) -> set:
    return {p.relative_to(root) for p in root.rglob('*')}


def _python(code: str, cwd: Path, pythonpath: Path, timeout: float = 60) -> str:
    env = dict(os.environ, PYTHONPATH=str(pythonpath), PYTHONDONTWRITEBYTECODE='1')
    proc = subprocess.run([sys.executable, '-c', code], cwd=cwd, env=env, timeout=timeout,
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc.stdout + proc.stderr


LOAD_AND_FIT = """
import logging
import numpy as np
from itrs_ros.core.tree import fit, native
logging.basicConfig(format='LOG %(levelname)s %(name)s %(message)s')
print('MODULE', native.__file__)
print('LOADED', native.load() is not None)
print('ERROR', native.load_error())
rng = np.random.default_rng(0)
X, R = rng.integers(0, 2, (40, 4)), rng.random((40, 2))
a, b = fit(X, R, 0.01, 2), fit(X, R, 0.01, 2, engine='numpy')
assert a.objective == b.objective and fit(X, R, 0.01, 2).objective == a.objective
"""


def test_the_source_tree_library_is_current() -> None:
    from itrs_ros.core.tree import native
    assert native.LIBRARY == ROOT / NATIVE_REL / 'treecore.so'
    assert native.up_to_date(), native.LIBRARY


def test_without_the_library_import_builds_nothing_and_falls_back_with_one_warning(
        tmp_path: Path) -> None:
    src = _copy_sources(tmp_path)
    before = _files(src)
    out = _python(LOAD_AND_FIT, cwd=tmp_path, pythonpath=src)
    assert f'MODULE {src}' in out
    assert 'LOADED False' in out
    assert 'treecore.so is missing' in out
    assert 'colcon build' in out and 'setup.py build_ext --inplace' in out
    warnings_logged = [line for line in out.splitlines() if line.startswith('LOG WARNING')]
    assert len(warnings_logged) == 1, out
    assert 'numpy' in warnings_logged[0] and 'colcon build' in warnings_logged[0]
    assert _files(src) == before


def test_a_stale_library_is_not_loaded(tmp_path: Path, monkeypatch) -> None:
    from itrs_ros.core.tree import native
    (tmp_path / 'treecore.cpp').write_text('// newer than the library')
    shutil.copy2(native.LIBRARY, tmp_path / 'treecore.so')
    os.utime(tmp_path / 'treecore.so', (1, 1))
    monkeypatch.setattr(native, 'SOURCE', tmp_path / 'treecore.cpp')
    monkeypatch.setattr(native, 'LIBRARY', tmp_path / 'treecore.so')
    monkeypatch.setattr(native, '_lib', None)
    monkeypatch.setattr(native, '_error', None)
    assert native.load() is None
    assert 'older than treecore.cpp' in native.load_error()
    with pytest.raises(RuntimeError, match='build_ext --inplace'):
        fit(np.zeros((4, 2)), np.ones((4, 2)), 0.0, 2, engine='native')


def test_in_place_build_is_idempotent_and_loads(tmp_path: Path) -> None:
    """``setup.py build_ext --inplace``, the step of ``colcon build --symlink-install``."""
    src = _copy_sources(tmp_path)
    cmd = [sys.executable, 'setup.py', '--quiet', 'build_ext', '--inplace']
    subprocess.run(cmd, cwd=src, check=True, timeout=120, capture_output=True)
    lib = src / NATIVE_REL / 'treecore.so'
    mtime = lib.stat().st_mtime_ns
    subprocess.run(cmd, cwd=src, check=True, timeout=120, capture_output=True)
    assert lib.stat().st_mtime_ns == mtime        # up to date: not compiled again
    assert not list((src / NATIVE_REL).glob('*.tmp'))
    out = _python(LOAD_AND_FIT, cwd=tmp_path, pythonpath=src)
    assert 'LOADED True' in out and 'LOG WARNING' not in out


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_plain_colcon_build_installs_the_library_and_the_install_loads_it(
        tmp_path: Path) -> None:
    (tmp_path / 'src').mkdir()
    src = _copy_sources(tmp_path / 'src')
    cmd = ['colcon', '--log-base', str(tmp_path / 'log'), 'build',
           '--base-paths', str(src), '--packages-select', 'itrs_ros',
           '--build-base', str(tmp_path / 'build'), '--install-base', str(tmp_path / 'install'),
           '--event-handlers', 'console_cohesion-', 'console_direct-', 'status-']
    proc = subprocess.run(cmd, cwd=tmp_path, timeout=150, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert not (src / NATIVE_REL / 'treecore.so').exists()    # nothing built in the source
    python = f'python{sys.version_info.major}.{sys.version_info.minor}'
    site = tmp_path / 'install/itrs_ros/lib' / python / 'site-packages'
    assert (site / NATIVE_REL / 'treecore.so').is_file()
    before = _files(tmp_path / 'install')
    out = _python(LOAD_AND_FIT, cwd=tmp_path, pythonpath=site)
    assert f'MODULE {site}' in out
    assert 'LOADED True' in out and 'LOG WARNING' not in out
    assert _files(tmp_path / 'install') == before

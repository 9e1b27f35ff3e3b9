"""
Tree search speed: itrs_ros.core.tree.fit against pystreed and GOSDT, side by side.

Data: X i.i.d. Bernoulli(0.5); rewards from a hidden depth-3 tree
plus N(0, 0.25^2) noise, clipped to [0, 1]; the "missing" variant observes each entry
with probability 0.7 (at least one per row). On the full-reward data we time
- ours: fit(X, R, lam=0, depth),
- pystreed: STreeDInstanceCostSensitiveClassifier(max_depth=depth).fit(X, 1 - R),
- gosdt: GOSDTClassifier on argmax labels (a different, easier objective; run in a
  subprocess with a memory cap, because it can exhaust memory at m = 64),
and check that ours reaches pystreed's objective (both optimise the same thing on
full rewards). On the missing-reward data only ours applies (pystreed rejects NaN).
Times are CPU seconds (the machine is shared; ratios are what to read), best of
--repeat runs.

    python -m bench.tree_speed --quick      # small subset, < 1 min
    python -m bench.tree_speed              # m in {32, 64}, N in {1000, 5000}, n in {2, 3},
                                            # depth 2-4
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
from pathlib import Path
import resource
import subprocess
import sys
import time

# CPU time is the measure; idle BLAS threads spinning in this process would count too.
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')

from itrs_ros.core import tree  # noqa: E402 (after the BLAS setting, which numpy reads)
import numpy as np  # noqa: E402


def make_data(seed: int, N: int, m: int, n: int,
              p_obs: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    X = rng.integers(0, 2, size=(N, m)).astype(np.uint8)
    feats = rng.choice(m, size=7, replace=False)   # hidden depth-3 tree: 1 + 2 + 4 tests
    leaf = np.zeros(N, dtype=np.int64)
    node = np.zeros(N, dtype=np.int64)
    for level in range(3):
        bit = X[np.arange(N), feats[node]]
        node = 2 * node + 1 + bit
        leaf = node
    means = rng.random((15, n))
    R = np.clip(means[leaf] + rng.normal(0.0, 0.25, size=(N, n)), 0.0, 1.0)
    if p_obs < 1.0:
        obs = rng.random((N, n)) < p_obs
        none = ~obs.any(axis=1)
        obs[np.nonzero(none)[0], rng.integers(0, n, size=int(none.sum()))] = True
        R = np.where(obs, R, np.nan)
    return X, R


def cpu_time(fn, repeat: int) -> tuple[float, object]:
    best, out = float('inf'), None
    for _ in range(repeat):
        t0 = time.process_time()
        out = fn()
        best = min(best, time.process_time() - t0)
    return best, out


GOSDT_CHILD = r"""
import json, resource, sys, time
import numpy as np, pandas as pd
from gosdt import GOSDTClassifier
args = json.loads(sys.argv[1])
d = np.load(args["path"])
clf = GOSDTClassifier(regularization=args["reg"], allow_small_reg=True,
                      depth_budget=args["depth"] + 1, time_limit=args["time_limit"])
t0 = time.process_time()
clf.fit(pd.DataFrame(d["X"]), d["y"])
print(json.dumps({"cpu": time.process_time() - t0,
                  "timeout": bool(getattr(clf, "timeout_", False))}))
"""


def run_gosdt(X: np.ndarray, y: np.ndarray, depth: int, time_limit: int, mem_gb: float,
              tmpdir: Path) -> str:
    path = tmpdir / 'gosdt_data.npz'
    np.savez(path, X=X, y=y)
    args = json.dumps({'path': str(path), 'reg': 1.0 / len(y), 'depth': depth,
                       'time_limit': time_limit})
    limit = int(mem_gb * 2 ** 30)

    def cap() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))

    try:
        proc = subprocess.run([sys.executable, '-c', GOSDT_CHILD, args], capture_output=True,
                              text=True,
                              preexec_fn=cap, timeout=time_limit + 60)
    except subprocess.TimeoutExpired:
        return 'timeout'
    if proc.returncode != 0:
        err = proc.stderr.lower()
        return 'out of mem' if (
            'memory' in err or 'bad_alloc' in err or proc.returncode < 0) else 'error'
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    return f'{res["cpu"]:.2f}' + (' (t/o)' if res['timeout'] else '')


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().split('\n')[0])
    ap.add_argument('--quick', action='store_true', help='small subset, under a minute')
    ap.add_argument('--repeat', type=int, default=1,
                    help='best of this many runs (ours, pystreed)')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--no-gosdt', action='store_true')
    ap.add_argument('--gosdt-time-limit', type=int, default=60, help='seconds per GOSDT run')
    ap.add_argument('--gosdt-mem-gb', type=float, default=6.0, help='address-space cap for GOSDT')
    ap.add_argument('--gosdt-max-depth', type=int, default=3, help='skip GOSDT above this depth')
    args = ap.parse_args()
    if args.quick:
        configs = [(32, 1000, 2, d) for d in (2, 3, 4)] + [(64, 1000, 2, 3), (32, 5000, 3, 4)]
        gosdt_depth = 2
    else:
        configs = [(m, N, n, d) for m, N, n in itertools.product((32, 64), (1000, 5000), (2, 3))
                   for d in (2, 3, 4)]
        gosdt_depth = args.gosdt_max_depth
    import pystreed
    from itrs_ros.core.tree import native
    if native.load() is None:
        raise SystemExit(f'the compiled tree core is unavailable: {native.load_error()}')
    print(f'# command: {" ".join([os.path.basename(sys.executable)] + sys.argv)}')
    gosdt = ('off' if args.no_gosdt else
             f'depth<={gosdt_depth}, {args.gosdt_time_limit}s, {args.gosdt_mem_gb}GB')
    print(f'# params: quick={args.quick} repeat={args.repeat} seed={args.seed} lam=0 '
          f'gosdt={gosdt} missing p_obs=0.7; CPU seconds')
    header = ('m', 'N', 'n', 'depth', 'ours', 'pystreed', 'ours/pystreed', 'same obj',
              'gosdt[argmax]', 'ours missing')
    print('| ' + ' | '.join(header) + ' |')
    print('|' + '---|' * len(header))
    tmpdir = Path(os.environ.get('TMPDIR', '/tmp')) / f'tree_speed_{os.getpid()}'
    tmpdir.mkdir(parents=True, exist_ok=True)
    worst = 0.0
    for m, N, n, depth in configs:
        X, R = make_data(args.seed + 1000 * m + N + 10 * n, N, m, n)
        t_ours, ours = cpu_time(lambda: tree.fit(X, R, 0.0, depth), args.repeat)
        clf = pystreed.STreeDInstanceCostSensitiveClassifier(max_depth=depth)
        t_streed, _ = cpu_time(lambda: clf.fit(X, 1.0 - R), args.repeat)
        theirs = 1.0 - R[np.arange(N), clf.predict(X)].mean()
        same = 'yes' if abs(ours.objective - theirs) < 1e-9 else (
            f'ours better by {theirs - ours.objective:.2e}' if ours.objective < theirs else
            f'NO ({ours.objective:.6f} vs {theirs:.6f})')
        if args.no_gosdt or depth > gosdt_depth:
            g = 'skipped'
        else:
            y = tree.argmax_labels(R)
            g = run_gosdt(X, y, depth, args.gosdt_time_limit, args.gosdt_mem_gb, tmpdir)
        Xm, Rm = make_data(args.seed + 1000 * m + N + 10 * n, N, m, n, p_obs=0.7)
        t_miss, miss = cpu_time(lambda: tree.fit(Xm, Rm, 0.0, depth), args.repeat)
        ratio = t_ours / max(t_streed, 1e-9)
        if depth == 4:
            worst = max(worst, ratio)
        print(f'| {m} | {N} | {n} | {depth} | {t_ours:.3f} | {t_streed:.3f} | {ratio:.2f} | '
              f'{same} | {g} | {t_miss:.3f}{"" if miss.optimal else " (not optimal)"} |',
              flush=True)
    print(f'# worst ours/pystreed at depth 4: {worst:.2f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())

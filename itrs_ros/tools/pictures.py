"""
Pictures of a training run: the learning curve and the learned tree (matplotlib, PNG).

* ``learning_curve``: physics runs spent against the held-out reward (% of the
  oracle) of the policy saved after each TrainStep, beside the best constant action
  and the runs Naive (every action of every visited state) would have spent.
* ``tree_picture``: each split as its encoder bit's input weights on the 8 x 8 depth
  grid (row 0 = top of the trailer); each leaf with its action, counts, means and
  whether its (epsilon, delta)-action is found.

  python -m itrs_ros.tools.pictures tree POLICY OUT.png
"""

from __future__ import annotations

import argparse
from pathlib import Path
import sys
from typing import Sequence

from itrs_ros.tools.policy_view import bit_meaning, walk
import numpy as np


def _pyplot():
    import matplotlib
    matplotlib.use('Agg')          # files only: no display on these machines
    import matplotlib.pyplot as plt
    return plt


def learning_curve(points: Sequence[tuple[int, float]], path: str | Path, *,
                   naive_runs: int | None = None, constant: dict[str, float] | None = None,
                   title: str = 'ITRS on the PyBullet trailer') -> Path:
    """
    Plot (physics runs, held-out reward %) points to ``path``.

    ``naive_runs``: what Naive would have spent on the same states (a vertical line);
    ``constant``: held-out reward % of always taking each action (the best is drawn).
    """
    if not points:
        raise ValueError('no learning-curve points to plot')
    plt = _pyplot()
    runs, reward = zip(*sorted(points))
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
    ax.plot(runs, reward, '.-', color='tab:green', lw=1.2, ms=4,
            label='ITRS policy after each TrainStep (held-out)')
    if constant:
        name, best = max(constant.items(), key=lambda kv: kv[1])
        ax.axhline(best, color='tab:gray', ls='--', label=f'best constant action ({name})')
    if naive_runs:
        ax.axvline(naive_runs, color='tab:red', ls=':',
                   label=f'Naive: {naive_runs} runs for the same states')
    ax.axhline(100.0, color='black', lw=0.8, alpha=0.5)
    ax.set_xlabel('physics runs (simulator calls)')
    ax.set_ylabel('held-out reward, % of the oracle')
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc='lower right', fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def _layout(policy) -> list[dict]:
    """Return the tree's nodes with plot positions: leaves spread evenly, splits above."""
    items = []
    stack: list[dict] = []
    next_leaf = [0]
    for depth, kind, payload in walk(policy):
        if kind == 'branch':
            continue
        node = {'kind': kind, 'payload': payload, 'level': depth // 2, 'children': []}
        while stack and stack[-1]['level'] >= node['level']:
            stack.pop()
        if stack:
            stack[-1]['children'].append(node)
        if kind == 'leaf':
            node['x'] = float(next_leaf[0])
            next_leaf[0] += 1
        else:
            stack.append(node)
        items.append(node)
    for node in reversed(items):          # parents after their children
        if node['kind'] == 'split':
            node['x'] = float(np.mean([c['x'] for c in node['children']]))
    return items


def tree_picture(policy, path: str | Path) -> Path:
    """Draw the policy's tree to ``path`` (see the module docstring)."""
    plt = _pyplot()
    items = _layout(policy)
    n_leaves = max(1, sum(1 for n in items if n['kind'] == 'leaf'))
    levels = max(n['level'] for n in items) + 1
    width, height = max(6.0, 2.6 * n_leaves), 2.4 * levels + 0.6
    fig = plt.figure(figsize=(width, height), dpi=100)
    ax = fig.add_axes([0, 0, 1, 1])
    ax.set_xlim(-0.6, n_leaves - 0.4)
    ax.set_ylim(-levels + 0.4, 0.7)
    ax.axis('off')
    weights = [bit_meaning(policy.binariser, n['payload']).depth_weights
               for n in items if n['kind'] == 'split']
    scale = max([float(np.abs(w).max()) for w in weights if w is not None] or [1.0])
    for node in items:
        x, y = node['x'], -node['level']
        for value, child in enumerate(node['children']):
            ax.plot([x, child['x']], [y - 0.25, -child['level'] + 0.3], color='0.5', lw=1)
            ax.text((x + child['x']) / 2, (y - 0.25 - child['level'] + 0.3) / 2, f'bit={value}',
                    ha='center', va='center', fontsize=8, color='0.3',
                    bbox={'fc': 'white', 'ec': 'none', 'pad': 1})
        if node['kind'] == 'split':
            meaning = bit_meaning(policy.binariser, node['payload'])
            fx, fy = ax.transData.transform((x, y))
            fw, fh = fig.transFigure.inverted().transform((fx, fy))
            size = 0.5 / levels
            inset = fig.add_axes([fw - size * height / width / 2, fh - size / 2 + 0.02,
                                  size * height / width, size * 0.9])
            if meaning.depth_weights is not None:
                inset.imshow(meaning.depth_weights, cmap='RdBu_r', vmin=-scale, vmax=scale)
            inset.set_xticks([])
            inset.set_yticks([])
            label = f'bit {node["payload"]}'
            if meaning.ehcpbu_weight is not None:
                label += f'\nehcpbu w {meaning.ehcpbu_weight:+.2f}'
            if meaning.bias is not None:
                label += f', b {meaning.bias:+.2f}'
            inset.set_title(label, fontsize=7)
        else:
            leaf = node['payload']
            rows = [f'leaf {leaf.leaf}: {leaf.action}',
                    'resolved' if leaf.resolved else 'unresolved']
            rows += [f'{n}: n={c} mean={"-" if np.isnan(m) else f"{m:.2f}"}'
                     for n, c, m in zip(policy.action_names, leaf.counts, leaf.means)]
            ax.text(x, y + 0.15, '\n'.join(rows), ha='center', va='top', fontsize=7,
                    family='monospace',
                    bbox={'fc': '#e6f4e6' if leaf.resolved else '#fdf1dc', 'ec': '0.4',
                          'boxstyle': 'round'})
    # two lines: one would run past the edges of a one-split tree's 6-inch figure
    fig.suptitle(f'policy {policy.policy_id}\nsplits as input weights on the 8x8 depth map '
                 '(red +, blue -), leaves with their evidence', fontsize=9, y=0.995)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog='itrs_pictures', description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest='command', required=True)
    tree = sub.add_parser('tree', help="draw a policy file's tree")
    tree.add_argument('policy')
    tree.add_argument('out')
    args = parser.parse_args(argv)
    from itrs_ros.core.policy import Policy
    try:
        policy = Policy.load(args.policy)
    except (OSError, ValueError, KeyError) as exc:
        print(f'itrs_pictures: error: cannot read {args.policy}: {exc}', file=sys.stderr)
        return 1
    print(tree_picture(policy, args.out))
    return 0


if __name__ == '__main__':
    sys.exit(main())


# -- the main job's pictures -------------------------------------------------------------
CURVE_DIR = 'curve'                 # policy snapshots, one per TrainStep, under the run folder
HELD_OUT_FILE = 'held_out.npz'      # the held-out states and every action's reward


def snapshot_policy(policy_path: str | Path, runs: int) -> Path:
    """Keep a copy of the policy as it is after ``runs`` physics runs (for the curve)."""
    import shutil
    src = Path(policy_path)
    dst = src.parent / CURVE_DIR / f'policy_{int(runs):07d}.json'
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, dst)
    return dst


def save_held_out(policy_path: str | Path, X: np.ndarray, R: np.ndarray) -> Path:
    """Keep the held-out states and rewards beside the policy (to score the snapshots)."""
    path = Path(policy_path).parent / HELD_OUT_FILE
    np.savez(path, X=np.asarray(X), R=np.asarray(R))
    return path


def curve_points(run_dir: str | Path) -> list[tuple[int, float]]:
    """Score every policy snapshot of ``run_dir`` on its held-out states: (runs, reward %)."""
    from itrs_ros.core.itrs import evaluate
    from itrs_ros.core.policy import Policy

    run_dir = Path(run_dir)
    data = np.load(run_dir / HELD_OUT_FILE)
    X, R = data['X'], data['R']
    points = []
    for path in sorted((run_dir / CURVE_DIR).glob('policy_*.json')):
        policy = Policy.load(path)
        ev = evaluate(lambda xs, p=policy: np.array([p.decide(x).action for x in xs]), X, R)
        points.append((int(path.stem.split('_')[1]), float(ev.reward_pct)))
    return points


def write_run_pictures(run_dir: str | Path, summary: dict) -> dict:
    """
    Write the main job's pictures under ``run_dir/pictures``; return what was written.

    A picture that cannot be made is reported under ``errors`` with its reason; the
    others are still written (a failed picture must not fail the run).
    """
    from itrs_ros.core.policy import Policy
    from itrs_ros.tools.render import render_episode

    run_dir = Path(run_dir)
    out = run_dir / 'pictures'
    written: dict = {'errors': {}}
    try:
        training, held = summary['training'], summary['held_out']
        written['learning_curve'] = str(learning_curve(
            curve_points(run_dir), out / 'learning_curve.png',
            naive_runs=int(training['naive_simulations']), constant=held['always_reward_pct']))
    except Exception as exc:  # noqa: BLE001  (reported, the run goes on)
        written['errors']['learning_curve'] = repr(exc)
    try:
        policy = Policy.load(summary['training']['policy_path'])
        written['tree'] = str(tree_picture(policy, out / 'tree.png'))
    except Exception as exc:  # noqa: BLE001
        written['errors']['tree'] = repr(exc)
    try:
        bag = summary['episode']['bag']['bag']
        written['episode'] = render_episode(bag, out / 'episode')
    except Exception as exc:  # noqa: BLE001
        written['errors']['episode'] = repr(exc)
    return written

"""
A learned policy in words and in input weights: what each split tests, what each leaf does.

A split tests one binary feature (a bit of the map Psi). What the bit means depends on
the binariser: an encoder bit is ``w . x + b > 0`` over the 8 x 8 depth map and
EHCPBU (its FC1 row, shown as weights on the depth grid); a reward bit is a linear
function of the same inputs too (a predicted reward, or the predicted difference of
two actions, above a threshold); a thermometer bit is one input above a threshold; an
identity bit is the input itself.
"""

from __future__ import annotations

from dataclasses import dataclass

from itrs_ros.core import bandits, perception
import numpy as np

DEPTH = perception.DEPTH_SIZE


@dataclass(frozen=True)
class BitMeaning:
    """What one binary feature of the policy's binariser tests."""

    text: str
    depth_weights: np.ndarray | None    # (8, 8) weights on the raw depth map, if any
    ehcpbu_weight: float | None = None
    bias: float | None = None


def _input_name(j: int) -> str:
    if j < DEPTH * DEPTH:
        return f'depth[{j // DEPTH}][{j % DEPTH}]'
    if j == DEPTH * DEPTH:
        return 'ehcpbu'
    return f'x[{j}]'


def bit_meaning(binariser, bit: int) -> BitMeaning:
    """Return what ``bit`` of ``binariser`` tests (encoder, reward bits, thermometer, identity)."""
    kind = getattr(binariser, 'kind', type(binariser).__name__)
    if kind == 'encoder':
        weight = binariser.net.fc1.weight.detach().numpy()[bit].astype(np.float64)
        bias = float(binariser.net.fc1.bias.detach().numpy()[bit])
        scale = np.asarray(binariser.x_scale, dtype=np.float64).reshape(-1)
        mean = np.asarray(binariser.x_mean, dtype=np.float64).reshape(-1)
        # The net sees (x - mean) / scale: on the raw inputs the weights are w / scale.
        raw = weight / scale
        raw_bias = bias - float(np.dot(raw, mean))
        top = np.argsort(-np.abs(raw))[:3]
        words = ', '.join(f'{_input_name(int(j))} {raw[j]:+.2f}' for j in top)
        depth = raw[:DEPTH * DEPTH].reshape(DEPTH, DEPTH) if raw.size >= DEPTH * DEPTH else None
        ehcpbu = float(raw[DEPTH * DEPTH]) if raw.size > DEPTH * DEPTH else None
        sign = '+' if raw_bias >= 0 else '-'
        return BitMeaning(f'encoder bit {bit}: w.x {sign} {abs(raw_bias):.2f} > 0 '
                          f'(largest |w|: {words})',
                          depth, ehcpbu, raw_bias)
    if kind == 'reward_bits':
        text, raw, raw_bias = binariser.describe(bit)
        depth = raw[:DEPTH * DEPTH].reshape(DEPTH, DEPTH) if raw.size >= DEPTH * DEPTH else None
        ehcpbu = float(raw[DEPTH * DEPTH]) if raw.size > DEPTH * DEPTH else None
        top = np.argsort(-np.abs(raw))[:3]
        words = ', '.join(f'{_input_name(int(j))} {raw[j]:+.2f}' for j in top)
        return BitMeaning(f'{text} (largest |w|: {words})', depth, ehcpbu, raw_bias)
    if kind == 'thermometer':
        levels = binariser.thresholds.shape[1]
        j, k = divmod(bit, levels)
        threshold = float(binariser.thresholds[j, k])
        depth = None
        if j < DEPTH * DEPTH:
            depth = np.zeros((DEPTH, DEPTH))
            depth[j // DEPTH, j % DEPTH] = 1.0
        return BitMeaning(f'{_input_name(j)} > {threshold:.3f}', depth)
    return BitMeaning(f'{_input_name(bit)} (a binary input)', None)


@dataclass(frozen=True)
class LeafView:
    """One leaf: the action it takes and the evidence for it."""

    leaf: int
    action: str
    counts: list[int]
    means: list[float]
    resolved: bool


def leaf_view(policy, leaf_id: int, counts, means, action: int) -> LeafView:
    """Return a leaf's action, counts, means and whether an (eps, delta)-action is found."""
    counts = np.asarray(counts)
    means = np.asarray(means, dtype=np.float64)
    resolved = bandits.leaf_resolved(counts, np.nan_to_num(means, nan=0.0), policy.t,
                                     policy.delta, policy.epsilon)
    return LeafView(int(leaf_id), policy.action_names[int(action)], [int(c) for c in counts],
                    [float(m) for m in means], bool(resolved))


def walk(policy):
    """
    Yield the tree's nodes depth first as (depth, kind, payload).

    Kinds: ('split', bit), ('branch', 0 or 1) before each child, ('leaf', LeafView).
    """
    def rec(node, depth):
        if node.is_leaf:
            yield depth, 'leaf', leaf_view(policy, node.leaf_id, node.counts, node.means,
                                           node.action)
            return
        yield depth, 'split', int(node.feature)
        for value, child in ((0, node.if_0), (1, node.if_1)):
            yield depth + 1, 'branch', value
            yield from rec(child, depth + 2)
    yield from rec(policy.tree.root, 0)


def _fmt_means(names, means) -> str:
    return ' '.join(f'{n}={"-" if np.isnan(m) else f"{m:.3f}"}' for n, m in zip(names, means))


def tree_text(policy) -> str:
    """Return the policy's tree as indented text, one line per split, branch and leaf."""
    tree = policy.tree
    names = policy.action_names
    lines = [f'policy {policy.policy_id or "(unsaved)"}: actions {list(names)}; '
             f't={policy.t} epsilon={policy.epsilon} delta={policy.delta}; '
             f'{tree.n_leaves} leaves, depth {tree.depth}',
             f'binariser: {getattr(policy.binariser, "kind", type(policy.binariser).__name__)} '
             f'({policy.binariser.m} bits)']
    for depth, kind, payload in walk(policy):
        pad = '  ' * depth
        if kind == 'split':
            lines.append(f'{pad}split on {bit_meaning(policy.binariser, payload).text}')
        elif kind == 'branch':
            lines.append(f'{pad}bit = {payload}:')
        else:
            leaf = payload
            counts = ' '.join(f'{n}={c}' for n, c in zip(names, leaf.counts))
            lines.append(f'{pad}leaf {leaf.leaf} -> {leaf.action} '
                         f'[{"resolved" if leaf.resolved else "unresolved"}] '
                         f'counts {counts}; means {_fmt_means(names, leaf.means)}')
    return '\n'.join(lines)

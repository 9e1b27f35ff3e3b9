"""
A trained ITRS policy.

Binariser (the map Psi) + decision tree + the NUSE settings that say whether a leaf
is resolved. One JSON file, written atomically (temporary file in the same directory,
fsync, rename), so a reader never sees half a policy. No ROS imports.
"""

from __future__ import annotations

import base64
import binascii
from dataclasses import dataclass
import hashlib
import importlib
import json
import os
from pathlib import Path
import tempfile
import time
from typing import Any, Iterable, Sequence

from itrs_ros.core import bandits
from itrs_ros.core.tree import Tree
import numpy as np

FORMAT_VERSION = 1
# The binariser classes a policy file may name. Loading imports the named module and
# runs the class's load(): a file naming anything else is refused before either, so a
# policy file from elsewhere cannot run code of its choosing.
BINARISER_CLASSES = frozenset({
    'itrs_ros.core.binarisers:ThermometerBinariser',
    'itrs_ros.core.binarisers:IdentityBinariser',
    'itrs_ros.core.binarisers:RewardBitsBinariser',
    'itrs_ros.core.encoder:EncoderBinariser',
})


@dataclass(frozen=True)
class PolicyDecision:
    action: int
    action_name: str
    leaf: int
    expected_reward: float     # mean observed reward of `action` in the leaf (NaN if none)
    resolved: bool             # the leaf holds an (epsilon, delta)-action
    counts: np.ndarray         # per action: observed training rewards in the leaf
    means: np.ndarray          # per action: their mean (NaN where none)
    overridden: bool = False   # `action` replaces the tree's, which was to be avoided


def _save_via_file(obj: Any) -> str:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / 'blob'
        obj.save(path)
        return base64.b64encode(path.read_bytes()).decode('ascii')


def _load_via_file(class_path: str, blob: str) -> Any:
    if class_path not in BINARISER_CLASSES:
        raise ValueError(f'binariser class {class_path!r} is not one of '
                         f'{sorted(BINARISER_CLASSES)}')
    module, _, name = class_path.partition(':')
    cls = getattr(importlib.import_module(module), name)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / 'blob'
        path.write_bytes(base64.b64decode(blob))
        return cls.load(path)


class Policy:
    def __init__(self, tree: Tree, binariser: Any, action_names: Sequence[str], *, t: int,
                 epsilon: float, delta: float, meta: dict | None = None):
        if tree.n_actions != len(action_names):
            raise ValueError(
                f'tree has {tree.n_actions} actions but action_names has {len(action_names)}')
        self.tree = tree
        self.binariser = binariser
        self.action_names = tuple(action_names)
        self.t = max(1, int(t))
        self.epsilon = float(epsilon)
        self.delta = float(delta)
        self.meta = dict(meta or {})
        self.policy_id = ''

    def decide(self, x: np.ndarray, avoid: Iterable[int] = ()) -> PolicyDecision:
        """
        Decide as the paper uses pi_t online: binarise, find the leaf, take its action.

        An action in ``avoid`` (an unload episode's actions that just changed nothing) is
        replaced by the leaf's best observed other action; the tree's action stands when
        every action is avoided.
        """
        xb = self.binariser.encode(np.asarray(x, dtype=np.float32)[None, :])[0]
        leaf, counts, means = self.tree.leaf_information(xb)
        action = int(self.tree.predict(xb[None, :])[0])
        avoided = {int(a) for a in avoid}
        others = [a for a in range(len(self.action_names)) if a not in avoided]
        overridden = action in avoided and bool(others)
        if overridden:
            value = np.nan_to_num(np.asarray(means, dtype=float), nan=-np.inf)
            action = max(others, key=lambda a: (value[a], -a))
        resolved = bandits.leaf_resolved(counts, np.nan_to_num(means, nan=0.0), self.t, self.delta,
                                         self.epsilon)
        return PolicyDecision(action=action, action_name=self.action_names[action], leaf=int(leaf),
                              expected_reward=float(means[action]), resolved=bool(resolved),
                              counts=np.asarray(counts), means=np.asarray(means),
                              overridden=overridden)

    # -- file format ---------------------------------------------------------------------
    def to_dict(self) -> dict:
        b = self.binariser
        return {'format_version': FORMAT_VERSION, 'action_names': list(self.action_names),
                't': self.t, 'epsilon': self.epsilon, 'delta': self.delta, 'meta': self.meta,
                'created': time.time(), 'tree': json.loads(self.tree.to_json()),
                'binariser': {'class': f'{type(b).__module__}:{type(b).__qualname__}',
                              'blob': _save_via_file(b)}}

    def save_atomic(self, path: str | os.PathLike) -> str:
        """Write the policy; return its id (content hash)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        text = json.dumps(self.to_dict(), sort_keys=True)
        self.policy_id = hashlib.sha256(text.encode()).hexdigest()[:16]
        fd, tmp = tempfile.mkstemp(prefix=f'.{path.name}.', dir=path.parent)
        try:
            with os.fdopen(fd, 'w') as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        return self.policy_id

    @classmethod
    def load(cls, path: str | os.PathLike) -> 'Policy':
        text = Path(path).read_text()
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f'policy file {path} is not JSON: {exc}') from exc
        if not isinstance(data, dict):
            raise ValueError(f'policy file {path} holds a JSON {type(data).__name__}, not an '
                             'object')
        if data.get('format_version') != FORMAT_VERSION:
            raise ValueError(
                f'policy file {path} has format_version {data.get("format_version")!r}, '
                f'this code reads {FORMAT_VERSION}')
        try:
            tree = Tree.from_json(json.dumps(data['tree']))
            binariser = _load_via_file(data['binariser']['class'], data['binariser']['blob'])
            policy = cls(tree, binariser, data['action_names'], t=data['t'],
                         epsilon=data['epsilon'], delta=data['delta'], meta=data.get('meta'))
        except (KeyError, TypeError, AttributeError, ValueError, binascii.Error) as exc:
            raise ValueError(f'policy file {path} is malformed: {type(exc).__name__}: '
                             f'{exc}') from None
        policy.policy_id = hashlib.sha256(text.encode()).hexdigest()[:16]
        return policy

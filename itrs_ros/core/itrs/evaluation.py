"""
Scoring a trained model on held-out states, comparing methods over one stream.

Section VII. No ROS imports.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
import os
from typing import Callable, Optional, Sequence

from itrs_ros.core.itrs.config import ITRSConfig, METHODS
from itrs_ros.core.itrs.trainer import Counters, IterationRecord, TrainedModel, Trainer, TreeFit
from itrs_ros.core.simulator import Simulator
from itrs_ros.core.store import Store
import numpy as np


@dataclass(frozen=True)
class Evaluation:
    n: int
    accuracy: float              # fraction of states where the chosen action is a best one
    reward_pct: float            # 100 * sum R[chosen] / sum max R (the oracle)


def evaluate(predict: Callable[[np.ndarray], np.ndarray] | TrainedModel, X: np.ndarray,
             R_full: np.ndarray) -> Evaluation:
    """
    Accuracy and reward percentage of the oracle on a held-out set.

    ``R_full`` holds every action's reward (or true mean) per state. A choice is
    accurate when it is one of the state's best actions (ties count).
    """
    X = np.atleast_2d(np.asarray(X, dtype=float))
    R_full = np.asarray(R_full, dtype=float)
    if R_full.ndim != 2 or R_full.shape[0] != X.shape[0]:
        raise ValueError(f'R_full must have shape ({X.shape[0]}, n), got {R_full.shape}')
    if not np.all(np.isfinite(R_full)):
        raise ValueError('R_full must be complete (no NaN): it is the oracle')
    fn = predict.predict if isinstance(predict, TrainedModel) else predict
    chosen = np.asarray(fn(X), dtype=np.int64)
    got = R_full[np.arange(X.shape[0]), chosen]
    best = R_full.max(axis=1)
    total = float(best.sum())
    return Evaluation(n=int(X.shape[0]), accuracy=float(np.mean(got >= best - 1e-12)),
                      reward_pct=100.0 * float(got.sum()) / total if total > 0 else 100.0)


def learning_curve(trainer: Trainer, X_test: np.ndarray, R_test: np.ndarray, every: int,
                   iterations: Optional[int] = None) -> list[tuple[int, int, Evaluation]]:
    """
    Run ``trainer`` and evaluate a model trained on D every ``every`` iterations.

    Returns (iteration, simulations so far, evaluation) triples. Baselines are
    trained only at these checkpoints (they do not need a tree while collecting).
    """
    points: list[tuple[int, int, Evaluation]] = []

    def cb(tr: Trainer, rec: IterationRecord) -> None:
        if tr.counters.iterations % every == 0:
            if not tr.model_is_current():
                tr.retrain()
            points.append((tr.counters.iterations, tr.counters.simulations,
                           evaluate(tr.model, X_test, R_test)))

    trainer.run(iterations, callback=cb, train_at_end=False)
    return points


@dataclass
class MethodRun:
    """One method's run in :func:`compare_methods`."""

    method: str
    curve: list[tuple[int, int, Evaluation]]   # (iteration, simulations, evaluation)
    counters: Counters
    state_ids: list[int]                       # the state stream it saw


def compare_methods(make_sim: Callable[[], Simulator], config: ITRSConfig,
                    X_test: np.ndarray, R_test: np.ndarray, iterations: int, every: int,
                    directory: str, methods: Sequence[str] = METHODS,
                    fit_tree: Optional[TreeFit] = None) -> dict[str, MethodRun]:
    """
    Run each method from a fresh simulator and a fresh store, same config and seed.

    The simulator is ``make_sim()``, the store ``<directory>/<method>.sqlite``; the
    held-out (X_test, R_test) is scored every ``every`` iterations (section VII.A/B).
    """
    out: dict[str, MethodRun] = {}
    for method in methods:
        path = os.path.join(directory, f'{method}.sqlite')
        if os.path.exists(path):
            raise ValueError(f'directory {directory!r} already holds {method}.sqlite')
        with Store(path) as st:
            tr = Trainer(make_sim(), st, config, method=method, fit_tree=fit_tree)
            curve = learning_curve(tr, X_test, R_test, every=every, iterations=iterations)
            out[method] = MethodRun(method, curve, Counters(**asdict(tr.counters)),
                                    [r.state_id for r in tr.history])
    return out


def simulations_to_reach(points: Sequence[tuple[int, int, Evaluation]], accuracy: float,
                         consecutive: int = 1) -> Optional[int]:
    """
    Return the simulations spent when test accuracy first reached ``accuracy``.

    The level must then hold for ``consecutive`` checkpoints (section VII.B waits for
    10 iterations); None if never.
    """
    run = 0
    for k, (_it, sims, ev) in enumerate(points):
        run = run + 1 if ev.accuracy >= accuracy - 1e-12 else 0
        if run == consecutive:
            return points[k - consecutive + 1][1]
    return None

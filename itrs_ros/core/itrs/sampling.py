"""
Which needy arm a state runs under the 'plausible' sample rule (beyond the paper).

Algorithm 3 may sample any arm of chi_t, so the choice among a state's needy arms is
free. A ridge reward model of D (every state, not only the leaf's) predicts mu_a(x)
with standard deviation s_a(x); an arm is plausible while
mu_a + w s_a >= max_b (mu_b - w s_b), and of the plausible arms the one with the
largest s_a is run: the state's run goes where it can still change the decision and
is least known. 'plausible_leaf' runs, of the plausible arms, the one the state's leaf
has sampled least (the 'one' rule's balance within the leaf, without the arms the
model rules out at x).

No ROS imports.
"""

from __future__ import annotations

from typing import Iterable, Optional

from itrs_ros.core.imputation import RidgeRewards
import numpy as np

PLAUSIBLE_MIN_ROWS = 8     # observed rows per action before the spreads are trusted


def plausible_action(model: Optional[RidgeRewards], x: np.ndarray, candidates: list[int],
                     ran: Iterable[int], width: float,
                     counts: Optional[np.ndarray] = None) -> Optional[int]:
    """
    Return the arm of ``candidates`` to run on state x, or None (no rule applies).

    With ``counts`` (the leaf's tau_i,t) the least sampled plausible arm is returned
    instead of the least known one. ``ran`` holds the arms already run on the state (a
    state seen before): a plausible arm not yet run is preferred; when every plausible
    candidate was run, the most promising of them is returned, so the state costs no
    new run (its commit reuses that run). None until every action has
    PLAUSIBLE_MIN_ROWS observed rows, or when no candidate is plausible.
    """
    if model is None or np.min(model.n_observed) < PLAUSIBLE_MIN_ROWS:
        return None
    mu = model.predict(x)[0]
    sd = model.predict_sd(x)[0]
    floor = float(np.max(mu - width * sd))
    plausible = [a for a in candidates if mu[a] + width * sd[a] >= floor]
    done = set(ran)
    fresh = [a for a in plausible if a not in done]
    if fresh and counts is not None:
        return int(min(fresh, key=lambda a: (counts[a], a)))
    if fresh:
        return int(max(fresh, key=lambda a: (sd[a], -a)))
    return int(max(plausible, key=lambda a: (mu[a], -a))) if plausible else None

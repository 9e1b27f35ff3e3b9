"""
Multi-armed bandit routines of the paper (section IV, section V, appendix).

Line numbers cite the algorithms as typeset (algorithmic[1], every statement numbered,
no end lines).

- :func:`pac_samples`: the Naive (epsilon, delta)-PAC sample complexity (Algorithm 1).
- :func:`successive_elimination`: (0, delta)-PAC Successive Elimination for uniformly
  sampled arms (Algorithm 2), optionally stopped early as the (epsilon, delta) version.
- :func:`select_actions`: the ``SelectActions`` routine of Non-Uniform Successive
  Elimination (Algorithm 3), the rejection rule that ITRS applies at every leaf.
- :func:`leaf_resolved`: whether an (epsilon, delta)-action has been found at a leaf.
- :func:`kl_radius`: a tighter confidence radius for rewards in [0, 1] (KL/Chernoff),
  ``RADIUS_RULES['kl']``; the paper's rule stays the default (docs/bounds.md).

Rewards are in [0, 1]. No ROS imports.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Callable, Mapping, Sequence, Union

import numpy as np


# A confidence-radius rule maps (counts, t, n_actions, delta) to one radius per action;
# a count of 0 must give +inf. Kept as a pluggable table so that tighter bounds
# (issue #6) can be added next to the paper's rule without touching the callers.
RadiusRule = Callable[[np.ndarray, int, int, float], np.ndarray]


def paper_radius(counts: np.ndarray, t: int, n_actions: int, delta: float) -> np.ndarray:
    """
    Algorithm 3 line 13 (SelectActions): eps_i,t = sqrt(2/tau_i,t * log(4 t^2 n / delta)).

    The appendix obtains it from Hoeffding's inequality with a union bound over arms and
    iterations (P(xi^c_i,t) <= delta / (2 t^2 n)). An unsampled arm gets +inf.
    """
    log_term = math.log(4.0 * t * t * n_actions / delta)
    counts = np.asarray(counts, dtype=float)
    radii = np.full(counts.shape, np.inf)
    sampled = counts > 0
    radii[sampled] = np.sqrt(2.0 / counts[sampled] * log_term)
    return radii


def _kl_bernoulli(p: float, q: float) -> float:
    """kl(p, q) = p log(p/q) + (1-p) log((1-p)/(1-q)), with 0 log 0 = 0."""
    q = min(max(q, 1e-300), 1.0 - 1e-16)
    out = 0.0
    if p > 0.0:
        out += p * math.log(p / q)
    if p < 1.0:
        out += (1.0 - p) * math.log((1.0 - p) / (1.0 - q))
    return out


def _kl_root(p: float, level: float, upward: bool, iterations: int) -> float:
    """
    Return the outer end of a bisection bracket of {q : kl(p, q) = level}, one side.

    kl(p, .) is monotone on each side of p; by Pinsker the root lies within
    sqrt(level / 2) of p, which (clipped to [0, 1]) is the initial bracket.
    """
    h = math.sqrt(level / 2.0)
    if upward:
        inner, outer = p, min(1.0, p + h)
    else:
        inner, outer = p, max(0.0, p - h)
    if _kl_bernoulli(p, outer) <= level:     # the whole bracket is feasible
        return outer
    for _ in range(iterations):
        mid = 0.5 * (inner + outer)
        if _kl_bernoulli(p, mid) <= level:
            inner = mid
        else:
            outer = mid
    return outer


def kl_confidence_bounds(counts: np.ndarray, means: np.ndarray, t: int, n_actions: int,
                         delta: float, iterations: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """
    KL (Chernoff) lower and upper confidence bounds of each action's mean.

    With c = log(4 t^2 n / delta) (the paper's log term, Algorithm 3 line 13):
    U_i = max{q >= r_hat_i : kl(r_hat_i, q) <= c / tau_i} and
    L_i = min{q <= r_hat_i : kl(r_hat_i, q) <= c / tau_i}. For tau_i i.i.d. rewards in
    [0, 1] with mean r_i, P(r_i > U_i) <= exp(-c) and P(r_i < L_i) <= exp(-c), so
    P(r_i not in [L_i, U_i]) <= delta / (2 t^2 n): the appendix's per-(i, t) budget
    (docs/bounds.md). Found by bisection inside Pinsker's bracket
    |q - r_hat| <= sqrt(c / (2 tau)), returning the outer end of the final bracket (a
    bound is never narrower than the exact root; 50 halvings leave < 1e-15 of slack).
    Unsampled actions get [0, 1].
    """
    counts = np.asarray(counts, dtype=float)
    means = np.asarray(means, dtype=float)
    lower = np.zeros(counts.shape)
    upper = np.ones(counts.shape)
    c = math.log(4.0 * t * t * n_actions / delta)
    for i in np.flatnonzero(counts > 0):
        p = min(max(float(means[i]), 0.0), 1.0)
        level = c / float(counts[i])
        lower[i] = _kl_root(p, level, False, iterations)
        upper[i] = _kl_root(p, level, True, iterations)
    return lower, upper


def kl_radius(counts: np.ndarray, t: int, n_actions: int, delta: float,
              means: np.ndarray | None = None) -> np.ndarray:
    """
    Return a KL (Chernoff) radius for [0, 1] rewards, for Algorithm 3's elimination.

    eps_i,t = max(U_i - r_hat_i, r_hat_i - L_i) with (L_i, U_i) from
    :func:`kl_confidence_bounds`: on the same event probability as the paper's radius
    (delta / (2 t^2 n) per action and iteration) |r_hat_i,t - r_i| <= eps_i,t, so the
    appendix's proof of Algorithm 3 goes through unchanged (docs/bounds.md). By
    Pinsker's inequality it never exceeds sqrt(log(4 t^2 n / delta) / (2 tau)), half of
    :func:`paper_radius` (the factor 2 is the constant of Hoeffding's inequality,
    2 exp(-2 tau eps^2), which the appendix states as 2 exp(-tau eps^2 / 2)); near
    r_hat = 0 or 1 it is much smaller. Needs the empirical means (``uses_means``);
    without them it returns that Pinsker/Hoeffding bound, which holds for every mean.
    An unsampled arm gets +inf.
    """
    counts = np.asarray(counts, dtype=float)
    if means is None:
        out = np.full(counts.shape, np.inf)
        sampled = counts > 0
        out[sampled] = np.sqrt(math.log(4.0 * t * t * n_actions / delta) / (2.0 * counts[sampled]))
        return out
    means = np.where(counts > 0, np.asarray(means, dtype=float), 0.5)
    lower, upper = kl_confidence_bounds(counts, means, t, n_actions, delta)
    radii = np.maximum(upper - means, means - lower)
    return np.where(counts > 0, radii, np.inf)


kl_radius.uses_means = True   # nuse_select passes means=r_hat_i,t to rules marked so


RADIUS_RULES: dict[str, RadiusRule] = {'paper': paper_radius, 'kl': kl_radius}


def _check_delta(delta: float) -> float:
    delta = float(delta)
    if not (0.0 < delta < 1.0):
        raise ValueError(f'delta must be in (0, 1), got {delta!r}')
    return delta


def pac_samples(n_actions: int, epsilon: float, delta: float) -> float:
    """
    Algorithm 1 line 1: tau = 4 / epsilon^2 * log(2 n / delta) samples per arm.

    With that many samples of every arm, the empirical best arm is epsilon-optimal with
    probability at least 1 - delta. The value is returned unrounded; a count tau_i is
    enough when tau_i >= pac_samples(...).
    """
    if int(n_actions) != n_actions or n_actions < 1:
        raise ValueError(f'n_actions must be a positive integer, got {n_actions!r}')
    epsilon = float(epsilon)
    if not (epsilon > 0.0 and math.isfinite(epsilon)):
        raise ValueError(f'epsilon must be a positive finite number, got {epsilon!r}')
    delta = _check_delta(delta)
    return 4.0 / (epsilon * epsilon) * math.log(2.0 * n_actions / delta)


@dataclass(frozen=True)
class Selection:
    """Everything ``SelectActions`` computed at one leaf (one row of the NUSE plot)."""

    kept: list[int]           # chi_t, ascending action indices
    radii: np.ndarray         # eps_i,t per action (inf where tau_i,t = 0)
    max_mean: float           # max_{j in chi} r_hat_j,t (nan if no action is sampled)
    max_radius: float         # max_i eps_i,t (the half-width of the plotted interval)

    @property
    def eliminated(self) -> list[int]:
        kept = set(self.kept)
        return [i for i in range(len(self.radii)) if i not in kept]


def _validated(counts: Sequence[float], means: Sequence[float], t: int,
               delta: float) -> tuple[np.ndarray, np.ndarray, int, float]:
    counts_a = np.asarray(counts, dtype=float)
    means_a = np.asarray(means, dtype=float)
    if counts_a.ndim != 1 or counts_a.size == 0:
        raise ValueError(f'counts must be a non-empty 1-D sequence, got shape {counts_a.shape}')
    if means_a.shape != counts_a.shape:
        raise ValueError(
            f'means must have the length of counts ({counts_a.size}), got shape {means_a.shape}')
    if not np.all(np.isfinite(counts_a)) or np.any(counts_a < 0):
        raise ValueError(f'counts must be finite and >= 0, got {counts_a.tolist()}')
    sampled = counts_a > 0
    m = means_a[sampled]
    if np.any(~np.isfinite(m)) or np.any(m < 0.0) or np.any(m > 1.0):
        raise ValueError(
            f'means must be in [0, 1] where counts > 0, got {means_a.tolist()}')
    if isinstance(t, bool) or int(t) != t or t < 1:
        raise ValueError(f't must be an integer >= 1, got {t!r}')
    return counts_a, means_a, int(t), _check_delta(delta)


def _radius_rule(bound: Union[str, RadiusRule]) -> RadiusRule:
    if callable(bound):
        return bound
    try:
        return RADIUS_RULES[bound]
    except KeyError:
        raise ValueError(
            f'bound must be one of {sorted(RADIUS_RULES)} or a callable, got {bound!r}') from None


def nuse_select(counts: Sequence[float], means: Sequence[float], t: int, delta: float,
                bound: Union[str, RadiusRule] = 'paper') -> Selection:
    """
    ``SelectActions`` of Algorithm 3 with its intermediate values.

    Line 13: eps_i,t from ``bound`` (the paper's Hoeffding radius by default; a rule
    with the attribute ``uses_means`` also receives ``means=r_hat``, as 'kl' does).
    Line 14: chi^c = {a_i : max_{j in chi} r_hat_j,t - r_hat_i,t > 2 max_i eps_i,t}, the
    max over all n actions (chi is the full action set in Algorithm 3).
    Line 15: chi_t = chi minus chi^c.
    An unsampled action has eps = inf, so while any action is unsampled nothing is
    eliminated (its mean may be nan).
    """
    counts_a, means_a, t, delta = _validated(counts, means, t, delta)
    n = counts_a.size
    rule = _radius_rule(bound)
    if getattr(rule, 'uses_means', False):        # e.g. 'kl': the radius depends on r_hat
        radii = np.asarray(rule(counts_a, t, n, delta, means=means_a), dtype=float)
    else:
        radii = np.asarray(rule(counts_a, t, n, delta), dtype=float)
    if radii.shape != counts_a.shape:
        raise ValueError(f'bound returned shape {radii.shape}, expected {counts_a.shape}')
    sampled = counts_a > 0
    max_radius = float(np.max(radii))
    max_mean = float(np.max(means_a[sampled])) if np.any(sampled) else math.nan
    if not math.isfinite(max_radius):
        kept = list(range(n))
    else:
        threshold = 2.0 * max_radius
        kept = [i for i in range(n) if not (max_mean - means_a[i] > threshold)]
    return Selection(kept=kept, radii=radii, max_mean=max_mean, max_radius=max_radius)


def select_actions(counts: Sequence[float], means: Sequence[float], t: int, delta: float,
                   bound: Union[str, RadiusRule] = 'paper') -> list[int]:
    """
    NUSE ``SelectActions`` (Algorithm 3): indices of the actions that may still be best.

    ``counts[i]`` is tau_i,t (samples of action i in the leaf), ``means[i]`` is
    r_hat_i,t, ``t`` the ITRS iteration, ``delta`` the failure probability. Returns
    the kept indices in ascending order. ``bound`` selects the confidence radius
    ('paper' = Algorithm 3 line 13; 'kl' = the KL/Chernoff radius, docs/bounds.md).
    """
    return nuse_select(counts, means, t, delta, bound).kept


def leaf_resolved(counts: Sequence[float], means: Sequence[float], t: int, delta: float,
                  epsilon: float, bound: Union[str, RadiusRule] = 'paper') -> bool:
    """
    Return True when an (epsilon, delta)-action has been found at the leaf.

    That is the negation of the simulate condition of Algorithm 4 line 17,
    "min tau_i,t < 4/eps^2 log(2n/delta) and |chi_t| > 1": the leaf is resolved when
    |chi_t| = 1 (NUSE has eliminated every other action, Algorithm 3 line 7) or when
    every kept action has tau_i,t >= pac_samples (the early stop of section V, "for all
    a_i in chi_t"). The min in line 17 is therefore taken over chi_t, as the text says,
    not over all actions: an eliminated action needs no more samples.
    """
    sel = nuse_select(counts, means, t, delta, bound)
    if len(sel.kept) == 1:
        return True
    tau = pac_samples(len(sel.radii), epsilon, delta)
    counts_a = np.asarray(counts, dtype=float)
    return bool(np.min(counts_a[sel.kept]) >= tau)


@dataclass(frozen=True)
class EliminationResult:
    """Outcome of :func:`successive_elimination`."""

    best: int                 # the returned arm
    counts: np.ndarray        # samples drawn per arm (initial ones included)
    means: np.ndarray         # empirical means per arm
    rounds: int               # iterations of the while loop run
    surviving: list[int]      # chi_tau when the loop stopped
    stopped_early: bool       # True when the (epsilon, delta) early stop fired


def successive_elimination(n_actions: int, delta: float, sample: Callable[[int], float],
                           initial: Sequence[Sequence[float]] | None = None,
                           epsilon: float | None = None,
                           max_rounds: int = 1_000_000) -> EliminationResult:
    """
    (0, delta)-PAC Successive Elimination (Algorithm 2) over a sampling callback.

    ``sample(i)`` draws one reward in [0, 1] of arm i. ``initial`` optionally holds the
    existing rewards per arm; Algorithm 2 assumes every arm has the same count tau, so
    unequal initial counts raise ``ValueError``. With ``epsilon`` the loop also stops
    once tau >= pac_samples(n, epsilon, delta) and returns argmax over chi_tau (the
    (epsilon, delta) version of section IV).
    """
    if int(n_actions) != n_actions or n_actions < 1:
        raise ValueError(f'n_actions must be a positive integer, got {n_actions!r}')
    n = int(n_actions)
    delta = _check_delta(delta)
    tau_stop = pac_samples(n, epsilon, delta) if epsilon is not None else math.inf
    sums = np.zeros(n)
    counts = np.zeros(n)
    if initial is not None:
        if len(initial) != n:
            raise ValueError(f'initial must hold {n} reward lists, got {len(initial)}')
        lengths = {len(r) for r in initial}
        if len(lengths) != 1:
            raise ValueError(
                f'initial must hold the same number of rewards per arm, got {sorted(lengths)}')
        for i, rewards in enumerate(initial):
            sums[i] = float(np.sum(rewards))
            counts[i] = len(rewards)

    def draw(i: int) -> None:
        r = float(sample(i))
        if not (0.0 <= r <= 1.0):
            raise ValueError(f'sample({i}) returned {r!r}, outside [0, 1]')
        sums[i] += r
        counts[i] += 1

    chi = list(range(n))
    # Line 4 needs tau >= 1 (eps_tau is undefined at tau = 0): sample every arm once.
    if counts[0] == 0:
        for i in chi:
            draw(i)
    tau = int(counts[0])
    rounds = 0
    stopped_early = False
    while len(chi) > 1:                                                     # line 3
        if tau >= tau_stop:
            stopped_early = True
            break
        if rounds >= max_rounds:
            break
        means = sums / counts
        eps = math.sqrt(2.0 / tau * math.log(4.0 * tau * tau * n / delta))  # line 4
        best_mean = max(means[j] for j in chi)
        chi = [i for i in chi if not (best_mean - means[i] > 2.0 * eps)]    # line 5
        for i in chi:                                                       # line 6
            draw(i)
        tau += 1                                                            # line 7
        rounds += 1
    means = np.divide(sums, counts, out=np.full(n, np.nan), where=counts > 0)
    best = max(chi, key=lambda i: (means[i], -i))                           # line 8
    return EliminationResult(best=int(best), counts=counts.astype(int), means=means,
                             rounds=rounds, surviving=list(chi), stopped_early=stopped_early)


def radius_rules() -> Mapping[str, RadiusRule]:
    """Return the available confidence-radius rules by name ('paper' is the paper's)."""
    return dict(RADIUS_RULES)

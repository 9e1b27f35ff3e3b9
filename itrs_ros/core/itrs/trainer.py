"""
Iterative Training with Rejection Sampling (Algorithm 4) and the paper's baselines.

Line numbers cite Algorithm 4 as typeset (every statement numbered, no end lines).

:class:`Trainer` runs the loop over any :class:`Simulator`, keeping the dataset D in an
:class:`itrs_ros.core.store.Store`:

one iteration = observe x_t -> encode x_hat_t -> LeafInformation of the current tree
-> SelectActions -> simulate the kept actions (commit=False), unless the state is
rejected -> TransitionState (commit=True) -> store -> retrain encoder + tree ->
RemainingLeaves.

``method`` selects the rule for which actions of a state are simulated:

- 'itrs': NUSE (Algorithm 3) at the state's leaf, the state rejected when the leaf is
  resolved (Algorithm 4 line 17). Which kept actions a non-rejected state simulates is
  ``sample_rule``: 'kept' (line 18, the paper), 'needy' (those short of pac_samples),
  'one' (the least sampled of those) or 'plausible' (of those, the one the reward
  model of D knows least among the arms it cannot rule out as the state's best:
  :mod:`itrs_ros.core.itrs.sampling`; 'plausible_leaf': the leaf's least sampled of
  those arms); with ``anneal`` the run goes on
  after L_t = 0 with tighter (epsilon_k, delta_k) stages (:func:`stage_parameters`).
  ``ITRSConfig.paper()`` is the published algorithm; docs/bounds.md sections 6-9
  give the arguments for the levers beyond it;
- 'naive': every action of every state (the paper's Naive baseline);
- 'random': a seeded random half of the actions of every state, at least one (the
  Random Rejector).

Same state stream for every method: the loop never chooses a state, it only commits
an action (TransitionState). With a backend whose successor state does not depend on
the committed action (the synthetic problem, a replay of a recorded table with the
'stream' rule) and the same ``seed``, all three methods see exactly the same states
(and, for the synthetic problem, the same reward for every action they both tried).
Episodes are reset with seeds derived from (seed, episode) only.

Counting (the cost model: every physics run costs one, trial or commit): a *selection
simulation* is a commit=False run of a candidate action; a *transition simulation* is
a commit of an action not already simulated on that state, under every transition
rule (a commit of an already tried action reuses that trial: it is free, and D gets
(x_t, a_r, r_r) once). A state seen again (a replay passing over its trailers twice)
keeps the outcomes stored for it: a (state, action) pair is run at most once.
``Counters.physics_runs`` is their sum, the figure every budget applies to.
*Rejected actions* are those of a visited state that were not simulated as
candidates, *rejected states* those where no candidate was simulated.

Transition rules (TransitionState, line 23): 'best_observed' commits the best action
tried on the state, else the tree's action; 'policy' the tree's action; 'random' a
seeded uniform action; 'explore' commits, on a rejected state, the plausible action
of the state's leaf with the fewest samples (see :meth:`Trainer._transition_action`),
else like 'best_observed'; 'plausible' commits, on a rejected state, the leaf's least
sampled of the kept actions the reward model of D cannot rule out as the state's best
(the 'plausible_leaf' sample rule's choice), else like 'best_observed'. 'stream' is an
ablation: it chooses like 'best_observed', counts the commit's physics run like every
rule, but does not store its tuple in D (the figures of the earlier cost model, which
did not count it either, are labelled as such in docs/results.md).

Resume: progress (t, current state, episode, counters, the candidate set of the
state being processed) is written to the store's meta in the same transaction as the
outcome it follows, so a new process with the same store continues without
re-simulating anything acknowledged. The simulator must be brought back to the stored
current state. A backend that writes state specs (``StateSpecs``: the PyBullet trailer,
the replay, the simulator client) has the current state's spec stored beside its id,
and a new process rebuilds the state from it (``load_state_spec``), even in a
simulator that never saw it. Otherwise the loop calls ``sim.restore(state_id)`` when
the backend has it (``Restorable``: the synthetic problem).

No ROS imports.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
import math
import time
from typing import Any, Callable, Optional

from itrs_ros.core import bandits, imputation
from itrs_ros.core.itrs.config import action_pairs, ITRSConfig, METHODS, ONE_RUN_RULES
from itrs_ros.core.itrs.sampling import plausible_action
from itrs_ros.core.perception import DEPTH_ROWS, FEATURE_DIM, MIRROR
from itrs_ros.core.simulator import BatchSimulator, Restorable, Simulator, StateSpecs
from itrs_ros.core.store import Store
import numpy as np


_META = 'itrs.'

TreeFit = Callable[..., Any]


@dataclass
class Counters:
    """Cumulative counts of one run (persisted for resume)."""

    iterations: int = 0          # states processed (initial ones included)
    selection_sims: int = 0      # commit=False runs of candidate actions
    transition_sims: int = 0     # commits of actions not already run on the state
    rejected_actions: int = 0    # candidate actions not simulated, summed over states
    rejected_states: int = 0     # states where no candidate was simulated
    initial_done: int = 0        # fully simulated initial states
    episode: int = 0
    stage: int = 0               # (epsilon_k, delta_k) stage of the annealed stop
    seen_skipped: int = 0        # states seen before given no new run (new_states_first)

    @property
    def physics_runs(self) -> int:
        """Physics runs spent: first runs of (state, action) pairs, trial or commit."""
        return self.selection_sims + self.transition_sims

    @property
    def simulations(self) -> int:
        """Return the physics runs (the name the callers knew)."""
        return self.physics_runs


@dataclass(frozen=True)
class IterationRecord:
    """One iteration of the loop; the NUSE plot uses max_mean +- max_radius."""

    t: int
    state_id: int
    phase: str                   # 'initial' or the method
    leaf_id: int                 # -1 when no tree was consulted
    counts: list[int]            # tau_i,t of the leaf
    means: list[float]           # r_hat_i,t of the leaf (nan where tau = 0)
    kept: list[int]              # chi_t (the candidate set)
    simulated: list[int]         # candidates actually simulated on this state
    rejected: bool               # no candidate simulated
    max_mean: float              # max_{j in chi_t} r_hat_j,t
    max_radius: float            # max_i eps_i,t
    transition_action: int
    transition_counted: bool
    transition_reward: float
    selection_sims: int          # cumulative
    transition_sims: int         # cumulative
    n_leaves: int
    remaining_leaves: int
    wall_seconds: float

    @property
    def simulations(self) -> int:
        return self.selection_sims + self.transition_sims


@dataclass
class Report:
    """What a run did, for the TrainStep service and the comparisons."""

    method: str
    counters: Counters
    n_leaves: int
    remaining_leaves: int
    dataset_size: int            # stored training tuples
    stopped: str                 # 'iterations' | 'resolved' | 'budget' | 'max_iterations'
    history: list[IterationRecord] = field(default_factory=list)

    @property
    def simulations(self) -> int:
        return self.counters.simulations


@dataclass
class TrainedModel:
    """The map Psi and the tree pi_t trained on D_t."""

    binariser: Any
    tree: Any
    n_train: int

    def features(self, X: np.ndarray) -> np.ndarray:
        return self.binariser.encode(np.atleast_2d(np.asarray(X, dtype=float)))

    def predict(self, X: np.ndarray) -> np.ndarray:
        return np.asarray(self.tree.predict(self.features(X)), dtype=np.int64)

    def leaf_information(self, x: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
        return self.tree.leaf_information(self.features(x)[0])


def episode_seed(seed: int, episode: int) -> int:
    """Reset seed of an episode, a function of (seed, episode) only, in [0, 2**31)."""
    return int(np.random.SeedSequence([int(seed), int(episode)]).generate_state(1)[0]) & 0x7FFFFFFF


def _default_fit_tree() -> TreeFit:
    from itrs_ros.core import tree
    return tree.fit


def new_binariser(config: ITRSConfig, width: Optional[int] = None) -> Any:
    """Return an unfitted map Psi of the kind the config names, for inputs of ``width``."""
    from itrs_ros.core.binarisers import make_binariser
    if config.binariser == 'encoder':
        return make_binariser('encoder', m=config.m, hidden=config.encoder_hidden,
                              epochs=config.encoder_epochs)
    if config.binariser == 'thermometer':
        return make_binariser('thermometer', levels=config.thermometer_levels)
    if config.binariser == 'reward_bits':
        return make_binariser('reward_bits', lam=config.ridge_lam,
                              levels=config.reward_bits_levels,
                              coupling=config.ridge_coupling,
                              mirror=_mirror(config.reward_bits_mirror, width))
    return make_binariser('identity')


def train_model(X: np.ndarray, R: np.ndarray, config: ITRSConfig,
                fit_tree: Optional[TreeFit] = None, binariser: Any = None,
                decide: Optional[np.ndarray] = None) -> TrainedModel:
    """
    Fit E_t on D_t, encode X_hat_t = E_t(X_t) and fit pi_t by OSDT (lines 7-9).

    A given ``binariser`` is used as it is (already fitted); a given ``decide`` is
    :func:`decision_rewards` of (X, R) already computed by the caller. With
    ``encoder_restarts`` = k > 1 the encoder is fitted k times (seeds seed, seed + 1,
    ...) and the model whose tree has the lowest training objective is kept: an
    encoder fit now and then lands on features the tree cannot use, and the
    objective on D, which every restart is scored on alike, shows it.
    """
    fit = fit_tree or _default_fit_tree()
    kwargs = {} if config.criterion == 'reward' else {'criterion': config.criterion}
    restarts = 1 if binariser is not None or config.binariser != 'encoder' else max(
        1, int(config.encoder_restarts))
    # With impute='ridge' the encoder and the tree search see D with its missing
    # rewards filled in; the leaves then keep the observed statistics for NUSE.
    if decide is None:
        decide = decision_rewards(X, R, config)
    best = None
    for r in range(restarts):
        enc = binariser if binariser is not None else new_binariser(
            config, np.shape(X)[1]).fit(X, decide, seed=config.seed + r)
        codes = enc.encode(X)
        tree = fit(codes, decide, config.lam, config.max_depth, config.tree_time_limit,
                   **kwargs)
        if decide is not R and hasattr(tree, 'refit_leaves'):
            tree = _observed_statistics(tree, codes, R, decide)
        objective = float(getattr(tree, 'objective', 0.0))
        if best is None or objective < best[0]:
            best = (objective, enc, tree)
    return TrainedModel(binariser=best[1], tree=best[2], n_train=int(X.shape[0]))


def decision_rewards(X: np.ndarray, R: np.ndarray, config: ITRSConfig,
                     model: Optional[imputation.RidgeRewards] = None) -> np.ndarray:
    """
    Return the rewards the tree decides on: R, or R with the missing ones filled in.

    A given ``model`` is the config's reward model already fitted on (X, R).
    """
    R = np.asarray(R, dtype=float)
    if config.impute == 'none' or not imputation.fill_changes(R, config.ridge_observed_weight):
        return R
    if model is None:
        model = reward_model(X, R, config)
    return imputation.decision_rewards(X, R, config.impute, config.ridge_lam,
                                       config.ridge_coupling, model,
                                       config.ridge_observed_weight)


def reward_model(X: np.ndarray, R: np.ndarray, config: ITRSConfig) -> imputation.RidgeRewards:
    """
    Fit the config's ridge reward model on D (the 'plausible' rule's, and the fill's).

    On perception features it has the world's structure: the left-right mirror and
    the shared part of each depth-map row (``ridge_mirror``, ``ridge_row_prior``).
    """
    layout = np.shape(X)[1] == FEATURE_DIM
    return imputation.RidgeRewards(
        config.ridge_lam, config.ridge_coupling,
        mirror=_mirror(config.ridge_mirror, np.shape(X)[1]),
        groups=DEPTH_ROWS if layout else None,
        group_prior=config.ridge_row_prior if layout else 0.0).fit(X, R)


def _mirror(enabled: bool, width: Optional[int]) -> Optional[np.ndarray]:
    """Return the left-right mirror when it is asked for and x has the perception layout."""
    return MIRROR if enabled and width == FEATURE_DIM else None


# The policy's reward model differs from the loop's in these settings only:
# the loop's setting -> the policy's.
POLICY_SETTINGS = {'ridge_row_prior': 'policy_row_prior', 'ridge_coupling': 'policy_coupling',
                   'ridge_observed_weight': 'policy_observed_weight'}


def policy_config(config: ITRSConfig) -> ITRSConfig:
    """
    Return the settings of the policy a run ends with (the policy_* ones in the loop's).

    The row prior, the coupled actions and the predictions in place of observed
    rewards measured better for the policy than in the loop's choices of what to run
    (docs/results.md, docs/levers.md), so the two differ only in them (:data:`POLICY_SETTINGS`).
    """
    swapped = {loop: getattr(config, policy) for loop, policy in POLICY_SETTINGS.items()}
    if all(getattr(config, loop) == value for loop, value in swapped.items()):
        return config
    return replace(config, **swapped)


def _observed_statistics(tree: Any, codes: np.ndarray, R: np.ndarray,
                         decide: np.ndarray) -> Any:
    """Return the searched tree with its actions kept and its statistics from observed R."""
    out = tree.refit_leaves(codes, R, decide=decide)
    out.optimal = bool(getattr(tree, 'optimal', False))
    out.lower_bound = float(getattr(tree, 'lower_bound', math.nan))
    return out


def remaining_leaves(tree: Any, t: int, epsilon: float, delta: float,
                     bound: str = 'paper') -> int:
    """
    Count the leaves where an (epsilon, delta)-action is yet to be found.

    Algorithm 4 RemainingLeaves (bandits.leaf_resolved is false).
    """
    left = 0
    for _leaf, counts, means, *_ in tree.leaves():
        if not bandits.leaf_resolved(counts, means, max(1, int(t)), delta, epsilon, bound):
            left += 1
    return left


def stage_parameters(config: ITRSConfig, stage: int) -> tuple[float, float]:
    """
    Return (epsilon_k, delta_k) of stage k of the annealed stop.

    Stage 0 is the configured (epsilon, delta). With ``anneal`` = a in (0, 1) every
    later stage shrinks epsilon by a and takes delta_k = delta / (k (k + 1)), so the
    later stages together spend at most delta (docs/bounds.md section 5). Without
    annealing every stage is stage 0.
    """
    k = int(stage)
    if not config.anneal or k <= 0:
        return config.epsilon, config.delta
    return config.epsilon * config.anneal ** k, config.delta / (k * (k + 1))


class BudgetSpent(Exception):
    """Raised inside an iteration when the next simulation would exceed the budget."""


class Trainer:
    """
    The ITRS loop (``method='itrs'``) or a baseline over one simulator and one store.

    ``fit_tree(X_bin, R, lam, max_depth, time_limit)`` defaults to itrs_ros.core.tree.fit.
    """

    def __init__(self, sim: Simulator, store: Store, config: ITRSConfig = ITRSConfig(),
                 method: str = 'itrs', fit_tree: Optional[TreeFit] = None) -> None:
        if method not in METHODS:
            raise ValueError(f'method must be one of {METHODS}, got {method!r}')
        self.sim = sim
        self.store = store
        self.config = config
        self.method = method
        self.fit_tree = fit_tree
        self.n_actions = len(sim.action_names)
        if self.n_actions < 1:
            raise ValueError('sim.action_names must not be empty')
        self._partner = action_pairs(config.paired_actions, list(sim.action_names))
        self.model: Optional[TrainedModel] = None
        self.rewards: Optional[imputation.RidgeRewards] = None   # 'plausible' rule's model
        self._model_size = -1          # dataset size the model was trained on
        self._full_size = 0            # dataset size of the last full retrain
        self._full_last_id = 0         # ... and the newest outcome it was fitted on
        self._stored_full: Optional[tuple[int, int]] = None   # that point, of a resumed run
        self._retrains = 0
        self._final: Optional[tuple[int, TrainedModel]] = None   # finish()'s (size, policy)
        self.history: list[IterationRecord] = []
        self.train_seconds = 0.0
        self.encoder_seconds = 0.0
        # Commits run but kept out of D ('stream'): so that a revisit does not run them
        # again (this process only; the ablation is not resumed across processes).
        self._unstored: dict[int, dict[int, float]] = {}
        self._open()

    # -- persistence ----------------------------------------------------------------

    def _open(self) -> None:
        st = self.store
        stored_method = st.get_meta(_META + 'method')
        if stored_method is None:
            names = st.get_meta('action_names')
            if names is not None and list(names) != list(self.sim.action_names):
                raise ValueError(f"store actions {names} differ from the simulator's "
                                 f'{list(self.sim.action_names)}')
            # outcomes imported from bags (itrs_cli import-bag) name their actions
            imported = st.imported_action_names()
            served = dict(enumerate(self.sim.action_names))
            if any(served.get(a) != n for a, n in imported.items()):
                raise ValueError(f'the imported outcomes name the actions {imported}, the '
                                 f'simulator serves {list(self.sim.action_names)}')
            self.counters = Counters()
            # Line 3: t = |D_t| / n (0 for an empty store; the initial states add to it).
            self.t = self.dataset_size() // self.n_actions
            self.pending: Optional[dict] = None
            state = self.sim.reset(episode_seed(self.config.seed, 0))      # line 4
            # One transaction: a store either is an ITRS run with all its keys or is not.
            st.update_meta({_META + 'method': self.method,
                            _META + 'config': self.config.to_dict(),
                            'n_actions': self.n_actions,
                            'action_names': list(self.sim.action_names),
                            **self._state_meta(), **self._progress_meta()})
            return
        if stored_method != self.method:
            raise ValueError(f'store was written by method {stored_method!r}, not {self.method!r}')
        stored_cfg = ITRSConfig.from_dict(st.get_meta(_META + 'config')).to_dict()
        current = self.config.to_dict()
        if stored_cfg != current:
            diff = {k: (v, current[k]) for k, v in stored_cfg.items() if current[k] != v}
            # The budget and the iteration cap may grow between sessions; nothing else.
            if set(diff) - {'budget', 'max_iterations'}:
                raise ValueError(f'config differs from the stored run: {diff}')
            st.set_meta(_META + 'config', current)
        self.counters = Counters(**st.get_meta(_META + 'counters'))
        self.t = int(st.get_meta(_META + 't'))
        self.pending = st.get_meta(_META + 'pending')
        full = st.get_meta(_META + 'full_retrain')
        if full is not None:
            self._stored_full = (int(full['size']), int(full['last_id']))
        state = int(st.get_meta(_META + 'state_id'))
        spec = st.get_meta(_META + 'state_spec')
        if spec and isinstance(self.sim, StateSpecs):
            rebuilt = self.sim.load_state_spec(spec, make_current=True)
            if int(rebuilt) != state:
                raise RuntimeError(f'cannot resume: the stored spec of state {state} '
                                   f'rebuilt state {rebuilt}')
        elif int(self.sim.state_id) != state:
            if not isinstance(self.sim, Restorable):
                raise RuntimeError(
                    f'cannot resume: the simulator is in state {self.sim.state_id}, the '
                    f'store continues from state {state}, and the backend can rebuild no '
                    'state (neither load_state_spec nor restore)')
            self.sim.restore(state)

    def _state_meta(self) -> dict:
        """Return the current state's id, and its spec when the backend writes specs."""
        state = int(self.sim.state_id)
        meta = {_META + 'state_id': state}
        if isinstance(self.sim, StateSpecs):
            meta[_META + 'state_spec'] = self.sim.state_spec(state)
        return meta

    def _progress_meta(self, **extra: Any) -> dict:
        # The last full retrain goes with every outcome, so that a resumed run refits
        # the same searched tree as the uninterrupted one (retrain_growth > 0).
        d = {_META + 'counters': asdict(self.counters), _META + 't': self.t,
             _META + 'pending': self.pending,
             _META + 'full_retrain': {'size': self._full_size, 'last_id': self._full_last_id}}
        d.update({_META + k: v for k, v in extra.items()})
        return d

    # -- model ------------------------------------------------------------------------

    def dataset(self):
        return self.store.load_arrays(self.n_actions)

    def retrain(self, full: bool = False) -> TrainedModel:
        """
        Run lines 7-9 of Algorithm 4 on the current store.

        With ``retrain_growth`` = g > 0 (and not ``full``), the encoder and the tree
        search are rerun only once D has grown by the fraction g since the last full
        retrain; in between, the tree keeps its structure and its leaf statistics
        (tau_i,t and r_hat_i,t, all that NUSE reads) are recomputed on the whole of D,
        so that no leaf is sampled on stale counts.
        """
        if self.config.skip_unchanged_retrain and self.model_is_current():
            return self.model
        arrays = self.dataset()
        size = int(arrays.counts.sum())
        g = self.config.retrain_growth
        if self.model is None and self._stored_full is not None:
            self._resume_searched_tree(size)
        # The 'plausible' rule reads the reward model of D as it is now; the fill reuses it.
        self.rewards = self._reward_model(arrays)
        if (not full and g > 0 and self.model is not None
                and size < (1.0 + g) * self._full_size):
            t0 = time.perf_counter()
            decide = decision_rewards(arrays.X, arrays.R, self.config, self.rewards)
            tree = self.model.tree.refit_leaves(
                self.model.features(arrays.X), arrays.R,
                decide=None if decide is arrays.R else decide)
            self.model = TrainedModel(binariser=self.model.binariser, tree=tree,
                                      n_train=int(arrays.X.shape[0]))
            self.train_seconds += time.perf_counter() - t0
            self._model_size = size
            return self.model
        # Nothing is stored between dataset() and here: the newest outcome is D's.
        self._full_size, self._full_last_id = size, self.store.last_outcome_id()
        keep_encoder = (self.model is not None and self.config.binariser == 'encoder'
                        and self._retrains % self.config.encoder_retrain_every != 0)
        self.model = self._search(arrays, self.rewards,
                                  self.model.binariser if keep_encoder else None)
        self._model_size = size
        self._retrains += 1
        return self.model

    def _reward_model(self, arrays) -> Optional[imputation.RidgeRewards]:
        if not (self.config.sample_rule.startswith('plausible')
                or self.config.transition == 'plausible'):
            return None
        return reward_model(arrays.X, arrays.R, self.config)

    def _search(self, arrays, rewards: Optional[imputation.RidgeRewards],
                binariser: Any = None) -> TrainedModel:
        """Fit the map and search the tree on ``arrays`` (lines 7-9, a full retrain)."""
        t0 = time.perf_counter()
        decide = decision_rewards(arrays.X, arrays.R, self.config, rewards)
        if binariser is None and self.config.encoder_restarts <= 1:
            binariser = new_binariser(self.config, arrays.X.shape[1]).fit(
                arrays.X, decide, seed=self.config.seed)
        t1 = time.perf_counter()
        model = train_model(arrays.X, arrays.R, self.config, self.fit_tree, binariser, decide)
        self.encoder_seconds += t1 - t0
        self.train_seconds += time.perf_counter() - t1
        return model

    def _resume_searched_tree(self, size: int) -> None:
        """
        Search again the tree of the stored run's last full retrain, on the data it had.

        Until D grows by ``retrain_growth`` past that point the run refits that tree's
        leaves; without it a resumed run would search a new tree at once and from then
        on decide unlike the uninterrupted one.
        """
        full_size, last_id = self._stored_full
        self._stored_full = None
        g = self.config.retrain_growth
        if not (g > 0 and 0 < full_size < size < (1.0 + g) * full_size):
            return                     # the next retrain is a full one in either run
        prefix = self.store.load_arrays(self.n_actions, max_id=last_id)
        if int(prefix.counts.sum()) != full_size:
            return                     # not the data that point was fitted on: search anew
        self.model = self._search(prefix, self._reward_model(prefix))
        self._full_size, self._full_last_id = full_size, last_id

    def dataset_size(self) -> int:
        """Training tuples in D (selection and counted transition outcomes)."""
        return self.store.count_outcomes(('selection', 'transition'))

    def finish(self) -> TrainedModel:
        """
        Return the model to publish once training is over: searched on the whole of D.

        Between full retrains (``retrain_growth`` > 0) the model is the last searched
        tree with its leaves refitted; the loop needs no more, but the policy a run
        ends with should be the tree search's on all the data it paid for. Its fill
        takes the policy's settings (:func:`policy_config`); when those differ from the
        loop's, the policy is a second search on D and the loop's model stays as it is.
        """
        published = self._published()
        if published is not None:
            return published
        size = self.dataset_size()
        if size > 0 and not (self.model_is_current() and self._full_size == self._model_size):
            self.retrain(full=True)
        model = self._ensure_model()
        final = policy_config(self.config)
        if final is not self.config and final.impute != 'none':
            # The loop's model stays as it is (NUSE's leaves); the policy is fitted apart.
            arrays = self.dataset()
            model = train_model(arrays.X, arrays.R, final, self.fit_tree)
        self._final = (size, model)
        return model

    def _published(self) -> Optional[TrainedModel]:
        """Return finish()'s policy when it was fitted on D as it is now, else None."""
        final = self._final
        return final[1] if final is not None and final[0] == self.dataset_size() else None

    def model_is_current(self) -> bool:
        """Return True when the model was trained on D as it is now."""
        return self.model is not None and self._model_size == self.dataset_size()

    def _ensure_model(self) -> TrainedModel:
        if self.model is None:
            return self.retrain()
        return self.model

    def remaining(self) -> tuple[int, int]:
        """Return (leaves, unresolved leaves) of the current tree ((0, 0) if none)."""
        if self.model is None:
            return 0, 0
        tree = self.model.tree
        epsilon, delta = stage_parameters(self.config, self.counters.stage)
        return int(tree.n_leaves), remaining_leaves(tree, self.t, epsilon, delta,
                                                    self.config.bound)

    # -- one iteration ----------------------------------------------------------------

    def _budget_left(self) -> float:
        b = self.config.budget
        return math.inf if b is None else b - self.counters.physics_runs

    def _candidates(self, x: np.ndarray, ran: frozenset = frozenset()
                    ) -> tuple[str, list[int], dict]:
        """
        Return the candidate set chi_t of the current state and the leaf information.

        ``ran`` holds the actions already run on this state (a state seen before).
        """
        n = self.n_actions
        info = {'leaf_id': -1, 'counts': [0] * n, 'means': [math.nan] * n,
                'max_mean': math.nan, 'max_radius': math.inf}
        if self.counters.initial_done < self.config.initial_states:
            return 'initial', list(range(n)), info        # the initial dataset D_t
        if self.method == 'naive':
            return 'naive', list(range(n)), info
        if self.method == 'random':
            rng = np.random.default_rng([self.config.seed, 0xA11CE, self.t])
            # Skip floor(n (1 - keep)) actions: half of them, rounded down, so >= 1 stays.
            keep = n - int(math.floor(n * (1.0 - self.config.random_keep) + 1e-9))
            return 'random', sorted(rng.choice(n, size=keep, replace=False).tolist()), info
        model = self._ensure_model()
        self._advance_stage()
        epsilon, delta = stage_parameters(self.config, self.counters.stage)
        pac_tau = bandits.pac_samples(n, epsilon, delta)
        # Lines 11-13: x_hat_t = E_t(x_t); leaf l of pi_t; LeafInformation(pi_t, l, D_t).
        leaf_id, counts, means = model.leaf_information(x)
        # Line 14: chi_t = SelectActions({tau_i,t}, {r_hat_i,t}).
        sel = bandits.nuse_select(counts, means, self.t, delta, self.config.bound)
        # Line 16 reads "S_hat, chi_t <- {}, {}"; emptying chi_t there would leave the
        # loop of line 18 nothing to simulate, so only S_hat is reset.
        info = {'leaf_id': int(leaf_id), 'counts': [int(c) for c in counts],
                'means': [float(m) for m in means], 'max_mean': sel.max_mean,
                'max_radius': sel.max_radius}
        # Line 17: simulate only if min_{i in chi_t} tau_i,t < 4/eps^2 log(2n/delta) and
        # |chi_t| > 1 (the min over chi_t: see bandits.leaf_resolved).
        counts_a = np.asarray(counts, dtype=float)
        info['resolved_kept'] = sel.kept
        if ran and self._skip_seen():
            # A state run before is committed with its best run action, at no cost.
            return 'seen', sorted(ran), info
        if len(sel.kept) > 1 and np.min(counts_a[sel.kept]) < pac_tau:
            needy = [a for a in sel.kept if counts_a[a] < pac_tau]
            if self.config.sample_rule == 'needy':
                # Algorithm 3 may sample any arm of chi_t: a kept action that already
                # has its pac_samples needs no more, so only the others are run.
                return 'itrs', needy, info
            if self.config.sample_rule in ONE_RUN_RULES:
                # One run per state, on the leaf's least sampled needy arm: the commit
                # reuses it, so the state costs one run and D gains the most states.
                # A state seen again offers its actions not yet run first.
                fresh = [a for a in needy if a not in ran] or needy
                a = None
                if self.config.sample_rule != 'one':
                    a = plausible_action(
                        self.rewards, x, needy, ran, self.config.plausible_width,
                        counts_a if self.config.sample_rule == 'plausible_leaf' else None)
                if a is None:
                    a = min(fresh, key=lambda a: (counts_a[a], a))
                # A paired action's partner is run too while its leaf needs it: the two
                # rewards of one state give their difference without the state's noise.
                p = self._partner.get(a)
                if p is not None and p in needy and p not in ran:
                    return 'itrs', [a, p], info
                return 'itrs', [a], info
            return 'itrs', sel.kept, info
        return 'itrs', [], info

    def _skip_seen(self) -> bool:
        """
        Return True when a state seen before should get no new run (new_states_first).

        A recorded trailer can come round again; its states then offer a second action
        where a new state would offer a first. Skipped revisits are held to fewer than
        the physics runs, so that once every state has been seen the runs go on.
        """
        c = self.counters
        return (self.config.new_states_first
                and self.config.sample_rule in ONE_RUN_RULES
                and c.seen_skipped < c.physics_runs)

    def _advance_stage(self) -> None:
        """
        Move to the next (epsilon_k, delta_k) stage while every leaf is resolved.

        Only with ``anneal``: Algorithm 4 would stop at L_t = 0 (line 6); here the
        budget goes on to the next, tighter stage instead. The stage lives in the
        counters, saved with every outcome, so a resumed run is in the same stage.
        """
        if not self.config.anneal or self.model is None:
            return
        for _ in range(64):                 # epsilon shrinks geometrically: bounded
            epsilon, delta = stage_parameters(self.config, self.counters.stage)
            if remaining_leaves(self.model.tree, self.t, epsilon, delta,
                                self.config.bound) > 0:
                return
            self.counters.stage += 1

    def _transition_action(self, tried: dict[int, float], x: np.ndarray,
                           info: Optional[dict] = None) -> int:
        """
        Choose TransitionState's a_r (Algorithm 4 line 23).

        'explore', on a state where nothing was tried: among the leaf's actions that
        NUSE keeps and whose mean is within ``explore_margin`` of the leaf's best (a
        plausible unloading step, never one the leaf shows to be clearly worse), the one
        with the fewest samples, so that the run the commit costs anyway feeds the
        leaf's least known arm. 'plausible', on a state where nothing was tried: of the
        actions NUSE keeps at the leaf, those the ridge reward model of D cannot rule out
        as the state's best (:func:`plausible_action`), the one the leaf has sampled
        least. The tree's own action would add to D only samples of the action it
        already prefers, which teaches the reward model nothing about the others where
        they lose. Otherwise it commits like 'best_observed'.
        """
        rule = self.config.transition
        if (rule in ('plausible', 'explore') and not tried and info is not None
                and info.get('leaf_id', -1) >= 0):
            counts = np.asarray(info['counts'], dtype=float)
            kept = info.get('resolved_kept') or list(range(self.n_actions))
            if rule == 'plausible':
                a = plausible_action(self.rewards, x, kept, (), self.config.plausible_width,
                                     counts)
                if a is not None:
                    return a
            else:
                means = np.asarray([math.nan if v is None else v for v in info['means']])
                sampled = [a for a in kept if counts[a] > 0]
                if sampled:
                    best = max(means[a] for a in sampled)
                    ok = [a for a in sampled if means[a] >= best - self.config.explore_margin]
                    return int(min(ok, key=lambda a: (counts[a], -means[a], a)))
        if rule in ('best_observed', 'stream', 'explore', 'plausible') and tried:
            best = max(tried.values())
            return min(a for a, r in tried.items() if r == best)
        if rule == 'random':
            rng = np.random.default_rng([self.config.seed, 0x7A, self.t])
            return int(rng.integers(self.n_actions))
        return int(self._ensure_model().predict(x)[0])

    def step(self) -> IterationRecord:
        """
        One iteration of Algorithm 4: lines 10-27, then lines 7-9 for the next one.

        Raises ``BudgetSpent`` (caught by :meth:`run`) when the next simulation would
        exceed the budget; what was simulated so far is stored and resumable.
        """
        started = time.perf_counter()
        st, sim, c = self.store, self.sim, self.counters
        if sim.done:                       # trailer empty: next episode
            c.episode += 1
            sim.reset(episode_seed(self.config.seed, c.episode))
            self.pending = None
            st.update_meta({**self._state_meta(), **self._progress_meta()})
        s = int(sim.state_id)
        # Lines 10-11: x_t = Phi(v_t), rounded to the float32 the store keeps, so the
        # live lookup and the training rows see the same values (bits at FC1's threshold).
        x = np.asarray(sim.observe(), dtype=np.float32).astype(float)
        st.add_state(s, x, episode=c.episode)
        # Outcomes of this state already stored (a crash mid-iteration, or the state
        # seen before on another pass over a replay): never run twice.
        tried: dict[int, float] = {}
        for row in st.outcomes(state_id=s):
            if row.kind in ('selection', 'transition'):
                tried.setdefault(row.outcome.action, row.outcome.reward)
        for a, r in self._unstored.get(s, {}).items():
            tried.setdefault(a, r)
        pending = self.pending if (self.pending and self.pending.get('state_id') == s
                                   and self.pending.get('t') == self.t) else None
        if pending is None:
            phase, kept, info = self._candidates(x, set(tried))
            pending = {'state_id': s, 't': self.t, 'phase': phase, 'kept': kept,
                       'info': _json_safe(info)}
            self.pending = pending
            # Only NUSE's candidate set depends on a model that a crash would retrain on
            # different data; the others are recomputed identically from t and seed.
            if phase == 'itrs':
                st.update_meta(self._progress_meta())
        phase, kept, info = pending['phase'], list(pending['kept']), pending['info']
        # Lines 18-22. A backend with ``simulate_many`` (a pool of simulators) runs the
        # candidates of the state concurrently; each outcome is stored as it arrives.
        todo = [a for a in kept if a not in tried]
        allowed = todo[:max(0, int(min(len(todo), self._budget_left())))]
        runs = (sim.simulate_many(s, allowed) if isinstance(sim, BatchSimulator)
                else (sim.simulate(s, a, commit=False) for a in allowed))
        for o in runs:
            c.selection_sims += 1
            st.add_outcome(o, 'selection', meta=self._progress_meta())
            tried[o.action] = float(o.reward)
        if len(allowed) < len(todo):
            raise BudgetSpent
        simulated = [a for a in kept if a in tried]
        a_r = self._transition_action({a: tried[a] for a in simulated}, x, info)  # line 23
        # The commit is a physics run unless it reuses a run of the same pair.
        counted = a_r not in tried
        stored = counted and self.config.transition != 'stream'
        if counted and self._budget_left() < 1:
            raise BudgetSpent
        o = sim.simulate(s, a_r, commit=True)
        if counted and not stored:
            self._unstored.setdefault(s, {})[int(a_r)] = float(o.reward)
        # Iteration bookkeeping, saved with the transition outcome (or alone).
        if phase == 'initial':
            c.initial_done += 1
        else:
            c.seen_skipped += int(phase == 'seen')
            c.rejected_actions += self.n_actions - len(simulated)
            c.rejected_states += int(not simulated)
        c.iterations += 1
        if counted:
            c.transition_sims += 1
        self.t += 1                                            # line 27
        self.pending = None
        progress = {**self._state_meta(), **self._progress_meta()}
        if stored:                                             # lines 24-25: extend D
            st.add_outcome(o, 'transition', meta=progress)
        else:
            st.update_meta(progress)
        # Lines 7-9 of the next iteration (retrain on D_{t+1}), then line 26 (L_{t+1}) on
        # that tree.
        needs_model = self.method == 'itrs' or self.config.transition == 'policy'
        if needs_model and (c.iterations % self.config.retrain_every == 0
                            or self.model is None):
            self.retrain()
        n_leaves, left = self.remaining()
        rec = IterationRecord(
            t=self.t - 1, state_id=s, phase=phase, leaf_id=int(info['leaf_id']),
            counts=list(info['counts']), means=[_nan(v) for v in info['means']],
            kept=list(info.get('resolved_kept', kept)), simulated=simulated,
            rejected=not simulated, max_mean=_nan(info['max_mean']),
            max_radius=_nan(info['max_radius'], math.inf),
            transition_action=int(a_r), transition_counted=bool(counted),
            transition_reward=float(o.reward), selection_sims=c.selection_sims,
            transition_sims=c.transition_sims, n_leaves=n_leaves, remaining_leaves=left,
            wall_seconds=time.perf_counter() - started)
        self.history.append(rec)
        return rec

    def run(self, iterations: Optional[int] = None,
            callback: Optional[Callable[['Trainer', IterationRecord], Optional[bool]]] = None,
            train_at_end: bool = True) -> Report:
        """
        Run up to ``iterations`` iterations (None: until a stop condition).

        Stops early when the budget is spent, when t reaches ``max_iterations`` (T), or
        (ITRS, ``stop_when_resolved``) when no leaf is left unresolved (line 6). A
        ``callback(trainer, record)`` returning True also stops the run.
        """
        if iterations is None and self.config.budget is None and (
                self.config.max_iterations is None) and not (
                self.method == 'itrs' and self.config.stop_when_resolved):
            raise ValueError('run needs iterations, a budget, max_iterations or the '
                             'resolved stop: nothing would end it')
        history: list[IterationRecord] = []
        stopped = 'iterations'
        done = 0
        if self._resolved_stop() and self.model is not None and (
                self.counters.initial_done >= self.config.initial_states):
            n_leaves, left = self.remaining()
            if n_leaves > 0 and left == 0:       # line 6 held when the last run ended
                iterations = 0
                stopped = 'resolved'
        while iterations is None or done < iterations:
            if self.config.max_iterations is not None and self.t >= self.config.max_iterations:
                stopped = 'max_iterations'
                break
            if self._budget_left() < 1:
                stopped = 'budget'
                break
            try:
                rec = self.step()
            except BudgetSpent:
                stopped = 'budget'
                break
            done += 1
            history.append(rec)
            if callback is not None and callback(self, rec):
                stopped = 'callback'
                break
            if (self._resolved_stop() and rec.phase != 'initial' and rec.n_leaves > 0
                    and rec.remaining_leaves == 0):
                stopped = 'resolved'
                break
        if train_at_end and self.dataset_size() > 0 and (
                not self.model_is_current()):
            self.retrain()
        n_leaves, left = self.remaining()
        return Report(method=self.method, counters=Counters(**asdict(self.counters)),
                      n_leaves=n_leaves, remaining_leaves=left,
                      dataset_size=self.dataset_size(), stopped=stopped, history=history)

    def _resolved_stop(self) -> bool:
        """Return True when L_t = 0 ends the run (line 6; not with ``anneal``)."""
        return (self.method == 'itrs' and self.config.stop_when_resolved
                and not self.config.anneal)

    def make_policy(self):
        """Return the trained model as an ``itrs_ros.core.policy.Policy`` (decision node)."""
        from itrs_ros.core.policy import Policy
        model = self._published() or self._ensure_model()
        return Policy(model.tree, model.binariser, list(self.sim.action_names), t=self.t,
                      epsilon=self.config.epsilon, delta=self.config.delta,
                      meta={'method': self.method, 'config': self.config.to_dict(),
                            'counters': asdict(self.counters)})


def _nan(v: Any, none: float = math.nan) -> float:
    return none if v is None else float(v)


def _json_safe(info: dict) -> dict:
    out = {}
    for k, v in info.items():
        if isinstance(v, float) and not math.isfinite(v):
            out[k] = None
        elif isinstance(v, list):
            out[k] = [None if isinstance(e, float) and not math.isfinite(e) else e for e in v]
        else:
            out[k] = v
    return out

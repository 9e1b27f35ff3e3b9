"""
The settings of one ITRS run (Algorithm 4's inputs and the loop's options).

No ROS imports.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, Optional

from itrs_ros.core import bandits
from itrs_ros.core.imputation import IMPUTE_RULES
from itrs_ros.core.settings import check, setting


METHODS = ('itrs', 'naive', 'random')
TRANSITIONS = ('best_observed', 'explore', 'plausible', 'policy', 'random', 'stream')
SAMPLE_RULES = ('kept', 'needy', 'one', 'plausible', 'plausible_leaf')
ONE_RUN_RULES = ('one', 'plausible', 'plausible_leaf')   # one run per state


@dataclass(frozen=True)
class ITRSConfig:
    """
    Settings of one training run.

    Stored in the store's meta; a resumed run must use the same values.
    """

    epsilon: float = setting(0.45, 'sub-optimality epsilon of the (epsilon, delta)-action '
                             '(the paper: 0.45)', low=1e-6, high=1.0)
    delta: float = setting(0.45, 'failure probability delta of NUSE (the paper: 0.45)',
                           low=1e-9, high=0.999999)
    lam: float = setting(0.005, 'per-leaf penalty of the tree objective', low=0.0, high=1.0)
    max_depth: int = setting(3, 'tree depth limit', low=0, high=8)
    binariser: str = setting('reward_bits', "map Psi to binary features ('encoder': the "
                             "paper's EncoderNet)",
                             choices=('encoder', 'thermometer', 'identity', 'reward_bits'))
    m: int = setting(16, 'binary features of the encoder (its width m)', low=1, high=256)
    encoder_epochs: int = setting(200, 'encoder training epochs per retrain', low=1,
                                  high=100000)
    encoder_hidden: tuple[int, ...] = setting((32,), 'hidden layer widths of the encoder head')
    encoder_restarts: int = setting(1, 'encoder fits per retrain; the one whose tree has '
                                    'the lowest training objective is kept (the paper: 1)',
                                    low=1, high=32)
    thermometer_levels: int = setting(2, 'thresholds per input of the thermometer map',
                                      low=1, high=64)
    reward_bits_levels: int = setting(1, 'thresholds per column of the reward_bits map',
                                      low=1, high=64)
    tree_time_limit: Optional[float] = setting(
        60.0, 'seconds per tree search (then the best tree found)', low=0.1, high=86400.0,
        none_as=0.0)
    criterion: str = setting('reward', "tree loss: 'reward' or the 'misclassification' "
                             'ablation', choices=('reward', 'misclassification'))
    transition: str = setting('plausible', 'TransitionState rule (Algorithm 4 line 23): '
                              "'best_observed' (the paper) commits the best action tried, "
                              "else the tree's; 'plausible' commits, on a rejected state, the "
                              "leaf's least sampled action among those the reward model "
                              "cannot rule out as the state's best; 'stream', an ablation, "
                              'keeps the commit out of D (its run still counts)',
                              choices=TRANSITIONS)
    seed: int = setting(0, 'seed of episodes and of the learner', low=0, high=2**31 - 1)
    initial_states: int = setting(1, 'first states with every action simulated '
                                  '(the paper, experiment 2: 4)', low=1, high=1000)
    max_iterations: Optional[int] = setting(None, 'T of Algorithm 4 line 6 (on t)', low=1,
                                            none_as=0)
    budget: Optional[int] = setting(None, 'stop once this many physics runs are spent',
                                    low=0, none_as=0)
    retrain_every: int = setting(1, 'tree (and encoder) retrain interval, iterations',
                                 low=1, high=100000)
    encoder_retrain_every: int = setting(1, 'encoder refit interval, in tree retrains',
                                         low=1, high=100000)
    stop_when_resolved: bool = setting(True, 'stop when no leaf is unresolved '
                                       '(Algorithm 4 line 6: L_t = 0)')
    bound: str = setting('paper', 'NUSE confidence radius rule',
                         choices=tuple(sorted(bandits.RADIUS_RULES)))
    random_keep: float = setting(0.5, 'Random Rejector: fraction of actions kept',
                                 low=1e-9, high=1.0)
    # Retraining on an unchanged D with the same seed returns the same model, so
    # skipping it changes no decision, only the wall time (rejected states under the
    # 'stream' transition add nothing to D).
    skip_unchanged_retrain: bool = setting(False, 'skip a retrain when D has not grown')
    retrain_growth: float = setting(0.05, 'refit encoder and tree only once D has grown by '
                                    'this fraction since the last full retrain, the leaf '
                                    'statistics in between (0: every retrain is full, the '
                                    'paper)', low=0.0, high=10.0)
    sample_rule: str = setting('plausible_leaf',
                               'which candidates a non-rejected state simulates: '
                               "'kept' (Algorithm 4 line 18: all of chi_t) or 'needy' "
                               '(the kept actions still short of pac_samples) or '
                               "'one' (the least sampled of those) or 'plausible' (of "
                               'those the reward model cannot yet rule out as best, the '
                               "one it knows least) or 'plausible_leaf' (of those, the "
                               "one the state's leaf has sampled least)",
                               choices=SAMPLE_RULES)
    new_states_first: bool = setting(False, 'one-run sample rules: a state run before (a '
                                     'recorded trailer come round again) gets no new run and '
                                     'is committed with its best run action, while such '
                                     'skips number fewer than the physics runs')
    paired_actions: str = setting('', 'one-run sample rules: pairs of actions, by name or '
                                  "index, written 'a/b' and separated by ';' (e.g. "
                                  "'sweep/sweep_long'): when a state's one run goes to one "
                                  'of a pair and the other is still needy and not yet run '
                                  'on the state, both are run, so D holds their difference '
                                  "on one state ('': off)")
    plausible_width: float = setting(2.0, "'plausible' rule: an action is plausible while "
                                     'its predicted reward plus this many standard '
                                     "deviations reaches the best action's minus as many",
                                     low=0.0, high=100.0)
    anneal: float = setting(0.7, 'after L_t = 0, go on with epsilon_k = epsilon * anneal^k '
                            'and delta_k = delta / (k (k + 1)) (0: stop or freeze, the '
                            'paper)', low=0.0, high=0.999)
    impute: str = setting('ridge', "rewards the tree decides on: 'none' (section VI.B: the "
                          "observed ones only, the paper) or 'ridge' (the missing ones "
                          'filled in by a ridge regression per action; NUSE still reads '
                          'only observed rewards)', choices=IMPUTE_RULES)
    ridge_lam: float = setting(10.0, 'ridge penalty of the per-action reward model '
                               "(impute='ridge', binariser='reward_bits')", low=1e-6,
                               high=1e6)
    ridge_mirror: bool = setting(True, 'the reward model (the fill and the plausible rules) '
                                 'fits each state as one observation seen as is and '
                                 'mirrored left to right, with the same rewards '
                                 '(perception.MIRROR; feature vectors of the perception '
                                 'layout only; the reward-bits map only with '
                                 'reward_bits_mirror)')
    reward_bits_mirror: bool = setting(False, 'the reward-bits map fits its model with the '
                                       'left-right mirror too (as ridge_mirror; feature '
                                       'vectors of the perception layout only)')
    ridge_row_prior: float = setting(0.0, 'the reward model (the fill and the plausible '
                                     'rules) gives the weights of each depth-map row a '
                                     'shared part with this many times the prior '
                                     'variance of one weight (perception.DEPTH_ROWS; '
                                     'feature vectors of the perception layout only; '
                                     '0: the plain ridge; measured at 30 in the loop '
                                     'and not kept there, docs/levers.md)', low=0.0, high=1e6)
    policy_row_prior: float = setting(10.0, 'ridge_row_prior of the reward model that fills '
                                      'D for the policy a run ends with (Trainer.finish, '
                                      "the fair count's checkpoint model); the loop's own "
                                      'retrains and plausible choices keep ridge_row_prior',
                                      low=0.0, high=1e6)
    policy_coupling: float = setting(0.95, 'ridge_coupling of the reward model that fills '
                                     'D and maps it to reward bits for the policy a run '
                                     "ends with (as policy_row_prior); the loop's own "
                                     'retrains and plausible choices keep ridge_coupling',
                                     low=0.0, high=0.99)
    policy_observed_weight: float = setting(0.0, 'ridge_observed_weight of the rewards the '
                                            'policy a run ends with decides on (as '
                                            'policy_row_prior; 0: the predictions of the '
                                            'reward model alone, observed rewards too)',
                                            low=0.0, high=1.0)
    ridge_observed_weight: float = setting(1.0, "impute='ridge': the tree decides on w r + "
                                           '(1 - w) r_hat for an observed reward r, r_hat the '
                                           "reward model's prediction (1: r as it is; "
                                           'missing rewards are r_hat)', low=0.0, high=1.0)
    ridge_coupling: float = setting(0.0, 'prior correlation of the actions in the ridge '
                                    'reward model, as a fraction of the correlation of '
                                    'their independent fits (0: independent)', low=0.0,
                                    high=0.99)
    explore_margin: float = setting(0.1, "'explore' transition: plausible actions are "
                                    "within this of the leaf's best mean", low=0.0,
                                    high=1.0)

    def __post_init__(self) -> None:
        bandits.pac_samples(2, self.epsilon, self.delta)   # validates epsilon and delta
        check(self)                  # every other range and choice, as declared above
        action_pairs(self.paired_actions)                  # validates its syntax

    @classmethod
    def paper(cls, **overrides: Any) -> 'ITRSConfig':
        """
        Return the paper's algorithm (Algorithm 4 with Algorithm 3, section VII).

        Every lever beyond the paper is off: the Hoeffding radius, the fixed count
        stop, all of chi_t simulated, the commit of the best tried action (else the
        tree's), the stop at L_t = 0, a tree that decides on observed rewards only, and
        the EncoderNet as the map Psi.
        """
        base = {'epsilon': 0.45, 'delta': 0.45, 'bound': 'paper', 'transition': 'best_observed',
                'stop_when_resolved': True, 'sample_rule': 'kept', 'anneal': 0.0,
                'retrain_growth': 0.0, 'encoder_restarts': 1, 'impute': 'none',
                'binariser': 'encoder', 'ridge_mirror': False, 'ridge_row_prior': 0.0,
                'reward_bits_mirror': False, 'policy_row_prior': 0.0,
                'policy_coupling': 0.0, 'policy_observed_weight': 1.0}
        base.update(overrides)
        return cls(**base)

    def to_dict(self) -> dict:
        d = asdict(self)
        d['encoder_hidden'] = list(self.encoder_hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> 'ITRSConfig':
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f'config has unknown keys {sorted(unknown)}')
        d = dict(d)
        if 'encoder_hidden' in d:
            d['encoder_hidden'] = tuple(d['encoder_hidden'])
        return cls(**d)


def action_pairs(spec: str, names: Optional[list[str]] = None) -> dict:
    """
    Parse ``paired_actions`` ('a/b;c/d') into a map from each action to its partner.

    Without ``names`` only the syntax is checked and the tokens are returned as
    written; with them every token must be an action name or an index into them.
    """
    out: dict = {}
    for part in filter(None, (p.strip() for p in spec.split(';'))):
        tokens = [t.strip() for t in part.split('/')]
        if len(tokens) == 2 and all(tokens) and names is not None:
            tokens = [_action_index(t, names) for t in tokens]
        # Compared after the names are resolved: '0/pick' is one action twice.
        if len(tokens) != 2 or '' in tokens or tokens[0] == tokens[1]:
            raise ValueError(f"paired_actions: {part!r} is not a pair 'a/b' of two actions")
        a, b = tokens
        if a in out or b in out:
            raise ValueError(f'paired_actions: an action of {part!r} is in two pairs')
        out[a], out[b] = b, a
    return out


def _action_index(token: str, names: list[str]) -> int:
    if token in names:
        return names.index(token)
    if token.isdigit() and int(token) < len(names):
        return int(token)
    raise ValueError(f'paired_actions: {token!r} is neither an action name nor an index '
                     f'below {len(names)} (actions: {list(names)})')

"""bench/exp_*.py: parts run in separate processes combine into one result."""

import json
import os
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest


ROOT = Path(__file__).resolve().parents[2]
FAST = ['--seeds', '2', '--budgets', '20,40', '--binariser', 'thermometer']


def bench(script: str, *args: str, ok: bool = True) -> subprocess.CompletedProcess:
    module = 'bench.' + script.removesuffix('.py')
    res = subprocess.run([sys.executable, '-m', module, *args], cwd=ROOT,
                         capture_output=True, text=True, timeout=200)
    assert (res.returncode == 0) == ok, res.stderr[-3000:]
    return res


@pytest.fixture(scope='module')
def table(tmp_path_factory):
    path = tmp_path_factory.mktemp('exp') / 'dev.sqlite'
    bench('experiments_common.py', '--make-dev-table', str(path), '--episodes', '8',
          '--length', '12')
    return path


def runs(path: Path) -> dict:
    return json.loads(path.read_text())['runs']


def test_parts_run_apart_merge_into_the_same_result(table, tmp_path):
    t = ['--table', str(table), *FAST]
    bench('exp_budget.py', *t, '--methods', 'naive', '--json', str(tmp_path / 'a.json'))
    bench('exp_budget.py', *t, '--methods', 'itrs', '--json', str(tmp_path / 'b.json'))
    both = bench('exp_budget.py', *t, '--methods', 'naive,itrs', '--json',
                 str(tmp_path / 'ab.json'))
    merged = bench('exp_budget.py', *t, '--methods', 'naive,itrs', '--from-json',
                   f'{tmp_path / "a.json"},{tmp_path / "b.json"}', '--json',
                   str(tmp_path / 'm.json'), '--plot', str(tmp_path / 'm.png'))
    # nothing re-run
    assert 'budget' not in merged.stderr.split('# split by trailer')[1].split('# wrote')[0]
    assert runs(tmp_path / 'm.json') == runs(tmp_path / 'ab.json')
    assert merged.stdout == both.stdout and (tmp_path / 'm.png').stat().st_size > 0
    # Experiment 3 takes experiment 1's ITRS runs as its reward-sensitive curve.
    abl = bench('exp_ablation.py', *t, '--from-json', f'{tmp_path / "b.json"}:itrs=itrs-reward',
                '--json', str(tmp_path / 'c.json'))
    assert '# itrs-misclassification done' in abl.stderr and '# itrs-reward done' not in abl.stderr
    got = runs(tmp_path / 'c.json')
    assert got['itrs-reward'] == runs(tmp_path / 'b.json')['itrs']
    assert len(got['itrs-misclassification']) == 2
    bad = bench('exp_ablation.py', *t, '--from-json', f'{tmp_path / "b.json"}:nope=itrs-reward',
                ok=False)
    assert "has no runs labelled 'nope'" in bad.stderr


def test_a_dumped_variant_with_a_pair_in_its_name_is_one_file_read_back_whole(tmp_path):
    from bench.fair_count import dump_path
    from bench.learner_replay import runs_of
    variant = 'default+paired_actions=sweep/sweep_long'
    path = dump_path(str(tmp_path), variant, 2, 1, 7)
    assert os.path.dirname(path) == str(tmp_path)
    np.savez(path, X_test=np.zeros(1))
    assert runs_of(str(tmp_path)) == [{'path': path, 'variant': variant, 'fold_seed': 2,
                                       'fold': 1, 'seed': 7}]


def test_learner_replay_reproduces_the_loops_checkpoint_scores(table, tmp_path):
    """A learner fitted on the dumped D of a run scores what the fair count scored there."""
    dumps = tmp_path / 'dumps'
    bench('fair_count.py', '--table', str(table), '--folds', '2', '--seeds', '1',
          '--budgets', '20,40', '--variants', 'default,naive', '--dump', str(dumps),
          '--json', str(tmp_path / 'fc.json'))
    assert sorted(p.name for p in dumps.iterdir()) == [
        f'{v}_fs0_k{k}_s0.npz' for v in ('default', 'naive') for k in (0, 1)]
    out = bench('learner_replay.py', '--dumps', str(dumps), '--budgets', '20,40',
                '--bar-budget', '40', '--learners', 'default,default+lam=0.05',
                '--json', str(tmp_path / 'replay.json'))
    assert '## fold seed 0: 2 default runs, 2 naive runs' in out.stdout
    replay = {(r['variant'], r['fold'], r['budget'], r['learner']): r['reward_pct']
              for r in json.loads((tmp_path / 'replay.json').read_text())}
    loop = json.loads((tmp_path / 'fc.json').read_text())['results']
    for r in loop:
        for p in r['points']:
            if r['variant'] == 'default' or p['budget'] == 40:
                assert replay[(r['variant'], r['fold'], p['budget'], 'default')] == \
                    pytest.approx(p['reward_pct'], abs=1e-9)
    assert len(replay) == 2 * 2 * 2 + 2 * 2          # default: 2 folds x 2 budgets x 2 learners
    bad = bench('learner_replay.py', '--dumps', str(dumps), '--learners', 'default+nope=1',
                ok=False)
    assert "no config field 'nope'" in bad.stderr


def test_a_visit_capped_at_m_new_states_meets_more_trailers_each_from_its_start():
    from bench import experiments_common as ec
    from bench.one_per_state import stream_order
    t = ec.load_table(str(ROOT / 'data' / 'standard.sqlite'))
    whole, capped = stream_order(t, 3, 120), stream_order(t, 3, 120, per_visit=5)
    assert len(set(capped.tolist())) == len(capped) == 120
    assert np.array_equal(whole[:5], capped[:5])
    assert len(set(t.episode[capped].tolist())) > len(set(t.episode[whole].tolist()))
    firsts = {int(t.episode[r[0]]): int(r[0]) for r in t.episodes()}
    for e in set(t.episode[capped].tolist()):
        # A visit starts at the trailer's first state, so what it has met is a prefix.
        rows = capped[t.episode[capped] == e]
        assert np.array_equal(rows, firsts[int(e)] + np.arange(rows.size))
    with pytest.raises(ValueError, match='per_visit'):
        stream_order(t, 3, 10, per_visit=-1)


def test_trailers_in_flight_offer_their_current_states_and_drop_one_left_waiting():
    from bench import experiments_common as ec
    from bench.one_per_state import stream_order, TrailerPool
    t = ec.load_table(str(ROOT / 'data' / 'standard.sqlite'))
    # Always running the first candidate of a pool of one is the trainer's own order.
    one, met = TrailerPool(t, 3, 1, 0), []
    for _ in range(60):
        met.append(one.candidates()[0])
        one.advance(0)
    assert met == stream_order(t, 3, 60).tolist()
    pool, run = TrailerPool(t, 3, 4, 2), []
    for step in range(80):
        cands = pool.candidates()
        assert len(cands) == 4 and len(set(t.episode[cands].tolist())) == 4
        j = 0 if step % 2 else len(cands) - 1
        run.append(cands[j])
        pool.advance(j)
    assert len(set(run)) == len(run)             # each state is run once
    firsts = {int(t.episode[r[0]]): int(r[0]) for r in t.episodes()}
    run = np.asarray(run)
    for e in set(t.episode[run].tolist()):
        rows = run[t.episode[run] == e]
        assert np.array_equal(rows, firsts[int(e)] + np.arange(rows.size))
    # Two candidates are chosen in turn; the rest wait 2 steps at most, then leave.
    assert len(set(t.episode[run].tolist())) > 4


def test_an_oracle_set_keeps_the_actions_near_the_best_and_the_censored_fill_caps_them():
    from bench.one_per_state import censored_fill, oracle_set
    from itrs_ros.core.itrs import ITRSConfig
    truth = np.array([0.70, 0.66, 0.40, 0.60])
    assert oracle_set('within05', truth, truth, truth) == [0, 1]
    assert oracle_set('within10', truth, truth, truth) == [0, 1, 3]
    mu, sd = np.array([0.5, 0.6, 0.2, 0.45]), np.array([0.05, 0.02, 0.01, 0.0])
    assert oracle_set('kept1', mu, sd, truth) == [1]          # 0.5 + 0.05 < 0.6 - 0.02
    assert oracle_set('kept2', mu, sd, truth) == [1, 0]       # 0.5 + 0.10 >= 0.6 - 0.04
    # Action 1 does well wherever it is run, and is rejected where 0 is far better:
    # the runs alone predict it high there, the fill takes it down to 0's reward
    # minus the margin, and leaves every run reward and every unrejected gap alone.
    rng = np.random.default_rng(0)
    X = rng.normal(size=(60, 3))
    R = np.full((60, 2), np.nan)
    R[:40, 1] = 0.8 + 0.01 * rng.normal(size=40)
    R[40:, 0] = 0.5
    rejected = np.zeros((60, 2), dtype=bool)
    rejected[40:55, 1] = True
    out = censored_fill(X, R, rejected, ITRSConfig(), margin=0.05)
    assert np.array_equal(out[~np.isnan(R)], R[~np.isnan(R)])
    assert np.all(out[40:55, 1] <= 0.45 + 1e-12)
    assert np.isnan(out[55:, 1]).all() and np.isnan(out[:40, 0]).all()


def test_residuals_are_taken_on_the_trailer_left_out_and_its_mean_share_is_measured():
    from bench.residuals import leave_one_trailer_out, trailer_share
    from itrs_ros.core.itrs import ITRSConfig
    rng = np.random.default_rng(1)
    trailer = np.repeat(np.arange(6), 20)
    X = rng.normal(size=(120, 2))
    R = np.c_[0.5 + 0.1 * X[:, 0], 0.5 + 0.1 * X[:, 1] + 0.05 * rng.normal(size=120)]
    R[trailer == 2, 0] += 0.3                # one trailer far off on action 0 alone
    res = leave_one_trailer_out(X, R, trailer, ITRSConfig())
    # Fitted without trailer 2, the model has not seen its offset: the whole 0.3
    # stays in its residuals, less the others' share of the intercept.
    assert res[trailer == 2, 0].mean() > 0.25
    assert abs(res[trailer != 2, 0].mean()) < 0.1
    share = trailer_share(res, trailer)
    assert share[0] > 0.9 and share[1] < 0.5


def test_neighbours_residuals_are_paired_within_a_trailer_and_only_where_both_are_there():
    from bench.residuals import lag_correlation
    rng = np.random.default_rng(3)
    # Two trailers of 400 states; action 0's noise is a random walk's steps summed
    # over 3 (neighbours share two of three), action 1's is independent.
    trailer = np.repeat([0, 1], 400)
    rows = np.arange(800)
    steps = rng.normal(size=802)
    res = np.c_[steps[:-2] + steps[1:-1] + steps[2:], rng.normal(size=800)]
    res[400:, 0] = -res[:400, 0]          # a pair across the trailers' seam would be noise
    one = lag_correlation(res, trailer, rows, 1)
    assert abs(one[0] - 2 / 3) < 0.1 and abs(one[1]) < 0.1
    assert abs(lag_correlation(res, trailer, rows, 3)[0]) < 0.1
    # A state missing from the rows breaks its pair instead of pairing across the gap:
    # states 3k and 3k + 1 share their noise, 3k + 2 is missing.
    kept = np.sort(np.r_[0:800:3, 1:800:3])
    shared = np.repeat(rng.normal(size=(kept.size // 2, 2)), 2, axis=0)
    gap = lag_correlation(shared, np.zeros(kept.size, dtype=int), kept, 1)
    assert np.allclose(gap, 1.0)


def test_the_used_rule_runs_only_the_actions_the_complete_data_policy_chooses():
    from bench.one_per_state import _choose, used_actions
    from itrs_ros.core.itrs import ITRSConfig
    rng = np.random.default_rng(2)
    X = rng.normal(size=(300, 3))
    # Action 1 is best except where x0 > 0.5, where 2 is; 0 and 3 are never best.
    R = np.c_[np.full(300, 0.3), np.full(300, 0.6),
              np.where(X[:, 0] > 0.5, 0.9, 0.2), np.full(300, 0.5)]
    R = np.clip(R + 0.02 * rng.normal(size=R.shape), 0.0, 1.0)
    cfg = ITRSConfig()
    allowed = used_actions(X, R, cfg)
    assert allowed == [1, 2]
    # The least run of the allowed actions, whatever the others' counts.
    pick = _choose('used', X[0], X[:0], R[:0], np.array([0.0, 3.0, 2.0, 0.0]),
                   rng, cfg, R[0], allowed)
    assert pick == 2


def test_a_state_met_again_completes_its_pair_or_runs_its_least_run_action():
    from bench import experiments_common as ec
    from bench.one_per_state import stream_order
    from bench.revisits import met_rows, next_action
    t = ec.load_table(str(ROOT / 'data' / 'standard.sqlite'))
    met = met_rows(t, 3, 900)
    # The trainer's order with its repeats: first meetings are one_per_state's order.
    firsts = list(dict.fromkeys(met.tolist()))
    assert len(firsts) < met.size
    assert firsts == stream_order(t, 3, len(firsts)).tolist()
    counts = np.array([5.0, 1.0, 3.0, 4.0])
    partner = {2: 3, 3: 2}
    assert next_action('least', {}, counts, partner) == 1
    assert next_action('least', {1: 0.4}, counts, partner) == 2
    assert next_action('partner', {3: 0.5}, counts, partner) == 2
    assert next_action('partner', {0: 0.5}, counts, partner) == 1
    assert next_action('partner', {2: 0.5, 3: 0.4}, counts, partner) == 1
    # The plausible choice of an action already run costs nothing; so does a full state.
    assert next_action('plausible', {0: 0.5}, counts, partner, plausible=0) is None
    assert next_action('plausible', {0: 0.5}, counts, partner, plausible=3) == 3
    assert next_action('least', dict.fromkeys(range(4), 0.5), counts, partner) is None


def test_the_reward_terms_sum_to_the_recorded_rewards_and_one_penalty_is_the_reward_model():
    import dataclasses
    from bench import experiments_common as ec
    from bench.one_per_state import term_predictions
    from itrs_ros.core.itrs import ITRSConfig, policy_config
    from itrs_ros.core.itrs.trainer import reward_model
    from sim_bridge.outcome import reward, reward_terms
    t = ec.load_table(str(ROOT / 'data' / 'standard.sqlite'))
    rows = ec.complete_rows(t)[:200]
    terms = reward_terms(t.boxes_unloaded[rows], t.boxes_dropped[rows], t.damage[rows])
    assert np.allclose(sum(terms), t.reward[rows], atol=1e-12)
    assert float(sum(reward_terms(4, 1, 2.5))) == pytest.approx(reward(4, 1, 2.5))
    assert float(sum(reward_terms(-3, -1, -2.0))) == pytest.approx(reward(0, 0, 0.0))
    # One run per state, action by turn; a ridge fit is linear in its target, so with
    # the actions uncoupled and one penalty the three term models sum to the reward's.
    X = t.features[rows].astype(float)
    run = np.arange(rows.size) % t.n_actions
    mask = np.zeros(t.reward[rows].shape, dtype=bool)
    mask[np.arange(rows.size), run] = True
    R = np.where(mask, t.reward[rows], np.nan)
    T = [np.where(mask, term, np.nan) for term in terms]
    cfg = dataclasses.replace(ITRSConfig(), policy_coupling=0.0)
    whole = np.clip(reward_model(X, R, policy_config(cfg)).predict(X), 0.0, 1.0)
    assert np.allclose(term_predictions(X, T, cfg, (10.0, 10.0, 10.0)), whole, atol=1e-9)
    # A heavy penalty on a term shrinks its slopes: the predictions move.
    apart = term_predictions(X, T, cfg, (10.0, 1e4, 1e4))
    assert np.abs(apart - whole).max() > 1e-3

"""sim_bridge.replay: the replay Simulator over an oracle table, and its store round trip."""

from itrs_ros.core.perception import feature_vector
from itrs_ros.core.simulator import PhysicsCount, Simulator
from itrs_ros.core.store import Store
import numpy as np
import pytest
from sim_bridge.oracle import choose, run_episode, table_from_episodes
from sim_bridge.replay import OracleTable, ReplaySimulator
from sim_bridge.trailer_sim import TrailerSimulator


@pytest.fixture(scope='module')
def recorded():
    sim = TrailerSimulator(n_boxes=20, seed=0)
    episodes = [(seed, list(run_episode(sim, seed, max_steps=3))) for seed in (4, 9)]
    return sim, episodes, table_from_episodes(sim.action_names, episodes)


def test_replay_returns_the_recorded_outcomes(recorded):
    sim, episodes, table = recorded
    rep = ReplaySimulator(table)
    assert isinstance(rep, Simulator) and tuple(rep.action_names) == ('pick', 'sweep')
    assert not isinstance(rep, PhysicsCount)          # it looks outcomes up: no physics
    assert rep.reset(9) == episodes[1][1][0].state_id
    rows = episodes[1][1]
    np.testing.assert_array_equal(rep.observe(), rows[0].features)
    for a in range(2):
        o = rep.simulate(rep.state_id, a)
        rec = rows[0].outcomes[a]
        assert (o.reward, o.boxes_unloaded, o.boxes_dropped, o.damage, o.next_state_id) == \
            (rec.reward, rec.boxes_unloaded, rec.boxes_dropped, rec.damage, rec.next_state_id)
        assert rep.state_id == rows[0].state_id


def test_recorded_outcomes_match_a_fresh_physics_run(recorded):
    sim, episodes, table = recorded
    seed, rows = episodes[0]
    fresh = TrailerSimulator(n_boxes=20, seed=seed)
    spec = sim.state_spec(rows[1].state_id)
    sid = fresh.load_state_spec(spec)
    assert sid == rows[1].state_id
    np.testing.assert_array_equal(feature_vector(fresh.features(sid)), rows[1].features)
    o = fresh.simulate(sid, 1)
    assert o.reward == rows[1].outcomes[1].reward
    assert o.next_state_id == rows[1].outcomes[1].next_state_id


def test_commit_moves_to_the_next_recorded_state_whatever_the_action(recorded):
    _, episodes, table = recorded
    rows = episodes[0][1]
    rep = ReplaySimulator(table, seed=4)
    for k in range(len(rows) - 1):
        other = 1 - rows[k].committed_action
        o = rep.simulate(rep.state_id, other, commit=True)
        assert o.committed and o.next_state_id == rows[k + 1].state_id == rep.state_id
    assert rep.done
    with pytest.raises(ValueError, match='cannot commit|not recorded'):
        rep.simulate(rep.state_id, 0, commit=True)


def test_replay_rejects_unknown_states_and_actions(recorded):
    _, _, table = recorded
    rep = ReplaySimulator(table)
    with pytest.raises(ValueError, match='unknown state id'):
        rep.simulate(42, 0)
    with pytest.raises(ValueError, match='action'):
        rep.simulate(rep.state_id, 2)
    with pytest.raises(ValueError, match='seed'):
        rep.reset(-3)
    assert rep.load_state_spec(rep.state_spec()) == rep.state_id


def test_store_round_trip(recorded, tmp_path):
    _, _, table = recorded
    with Store(tmp_path / 'oracle.sqlite') as st:
        table.to_store(st)
        assert st.count_outcomes('oracle') == 2 * (table.n_states - 2)
        back = OracleTable.from_store(st)
    assert back.action_names == table.action_names
    for name in ('state_ids', 'features', 'episode', 'seed', 'committed_action', 'reward',
                 'boxes_unloaded', 'boxes_dropped', 'damage', 'trailer_empty'):
        np.testing.assert_array_equal(getattr(back, name), getattr(table, name), err_msg=name)


def test_from_store_cuts_an_unfinished_episode(recorded, tmp_path):
    _, episodes, table = recorded
    seed, rows = episodes[0]
    partial = table_from_episodes(table.action_names, [(seed, rows)])
    with Store(tmp_path / 'p.sqlite') as st:
        st.set_meta('action_names', list(table.action_names))
        # Only the first state and its outcomes reached the store.
        st.add_state(rows[0].state_id, rows[0].features, seed=seed)
        for o in rows[0].outcomes:
            com = o.action == rows[0].committed_action
            st.add_outcome(partial.outcome(0, o.action, committed=com,
                                           next_id=rows[1].state_id if com else None), 'oracle')
        back = OracleTable.from_store(st)
    assert back.n_states == 1 and back.committed_action[0] == -1
    rep = ReplaySimulator(back)
    assert rep.done and rep.simulate(rep.state_id, 0).reward == rows[0].outcomes[0].reward


def test_table_validation():
    ok = {'action_names': ('pick', 'sweep'), 'state_ids': [1, 2], 'features': np.zeros((2, 3)),
          'episode': [0, 0], 'seed': [5, 5], 'committed_action': [0, -1],
          'reward': [[0.5, 0.2], [np.nan, np.nan]], 'boxes_unloaded': np.zeros((2, 2)),
          'boxes_dropped': np.zeros((2, 2)), 'damage': np.zeros((2, 2)),
          'next_state_id': [[2, 3], [-1, -1]], 'trailer_empty': np.zeros((2, 2))}
    rep = ReplaySimulator(OracleTable(**ok))
    assert rep.simulate(1, 0, commit=True).next_state_id == 2 and rep.done
    for change, match in [({'reward': [[1.5, 0.2], [np.nan, np.nan]]}, r'\[0, 1\]'),
                          ({'features': np.zeros((3, 3))}, 'features'),
                          ({'state_ids': [1, 1]}, 'distinct'),
                          ({'committed_action': [0, 0]}, 'committed_action'),
                          ({'reward': [[np.nan, 0.2], [np.nan, np.nan]]}, 'committed action'),
                          ({'episode': [1, 0], 'committed_action': [-1, -1]}, 'episode order')]:
        bad = dict(ok)
        bad.update(change)
        with pytest.raises(ValueError, match=match):
            OracleTable(**bad)


def test_choose_rules_are_deterministic():
    assert choose('best', [0.2, 0.7, 0.7], seed=1, step=0) == 1
    picks = [choose('mixed', [0.9, 0.1], seed=3, step=k, epsilon=0.5) for k in range(200)]
    assert picks == [choose('mixed', [0.9, 0.1], seed=3, step=k, epsilon=0.5) for k in range(200)]
    assert 0.6 < picks.count(0) / 200 < 0.9          # best 50 % + random half of 50 %
    with pytest.raises(ValueError, match='rule'):
        choose('greedy', [0.1], 0, 0)

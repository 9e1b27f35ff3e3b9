"""sim_bridge: trailer generation, exact state handling and physics sanity."""

import json
from pathlib import Path
import subprocess
import sys

from itrs_ros.core.simulator import Outcome, PhysicsCount, Simulator
import numpy as np
import pytest
from ros_harness import tampered_spec
from sim_bridge.actions import ActionResult, parse_action
from sim_bridge.snapshot import check_record
from sim_bridge.trailer import generate_trailer, TrailerConfig
from sim_bridge.trailer_sim import TrailerSimulator
from sim_bridge.world import box_aabbs, World

ROOT = Path(__file__).resolve().parents[2]
N = 40


def run_python(code: str) -> dict:
    """Run ``code`` in a fresh interpreter; it prints one JSON object."""
    out = subprocess.run([sys.executable, '-c', code], cwd=ROOT, capture_output=True, text=True,
                         timeout=120, env={'PYTHONPATH': str(ROOT), 'PATH': '/usr/bin:/bin'})
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.fixture(scope='module')
def sim():
    s = TrailerSimulator(n_boxes=N, seed=7)
    yield s
    s.close()


def test_same_seed_gives_same_trailer_in_another_process():
    here = generate_trailer(7, N).digest()
    there = run_python(
        'import json\nfrom sim_bridge.trailer import generate_trailer\n'
        'from sim_bridge.trailer_sim import TrailerSimulator\n'
        f's = TrailerSimulator(n_boxes={N}, seed=7)\n'
        f'print(json.dumps([generate_trailer(7, {N}).digest(), s.state_digest(), s.state_id]))')
    root = TrailerSimulator(n_boxes=N, seed=7)
    assert there == [here, root.state_digest(), root.state_id]
    assert generate_trailer(8, N).digest() != here


def test_generated_trailer_fits_and_has_floor_boxes():
    cfg = TrailerConfig()
    for seed in range(5):
        t = generate_trailer(seed, 200)
        lo, hi = box_aabbs(t.sizes, t.positions, t.orientations)
        assert t.n_boxes == 200 and t.fallen.sum() >= 1
        assert lo.min(axis=0)[0] > 0 and hi.max(axis=0)[0] < cfg.width
        assert lo[:, 2].min() > 0 and hi[:, 2].max() < cfg.height
        assert lo[:, 1].min() > 0 and hi[:, 1].max() < t.depth
        assert np.all(lo[t.fallen, 1] < lo[~t.fallen, 1].min())     # in front of the face
        assert len(set(t.type_index.tolist())) >= 3


SPILL = TrailerConfig(fallen_fraction_max=0.2, fallen_max=24, fallen_zone=1.6, fallen_stacked=0.3)


def test_collapsed_front_heaps_fallen_boxes_in_its_zone_and_comes_to_rest():
    t = generate_trailer(0, 150, SPILL)
    assert generate_trailer(0, 150, SPILL).digest() == t.digest()
    assert 12 <= t.fallen.sum() <= 24
    lo, hi = box_aabbs(t.sizes, t.positions, t.orientations)
    face = lo[~t.fallen, 1].min()
    assert np.all(
        lo[t.fallen, 1] >= max(face - 1.6, 0.05) - 0.01) and np.all(hi[t.fallen, 1] < face)
    on_floor = t.fallen & (lo[:, 2] < 0.01)
    stacked = t.fallen & ~on_floor
    assert stacked.sum() >= round(0.3 * t.fallen.sum()) and on_floor.sum() >= 1
    assert np.all(lo[stacked, 2] >= 0.2)
    s = TrailerSimulator(n_boxes=150, seed=0, config=SPILL)
    rec = s.record()
    assert len(rec.ids) == 150                       # nothing fell out while settling
    lo2, hi2 = box_aabbs(t.sizes[rec.ids], rec.positions, rec.orientations)
    assert lo2[:, 2].min() > -0.01 and hi2[:, 0].max() < SPILL.width + 0.01
    assert np.abs(rec.linear).max() < 0.1                # at rest
    assert (lo2[t.fallen[rec.ids], 2] > 0.15).sum() >= 1     # a heap still stands
    s.close()


def test_plain_trailers_keep_their_digests_and_settings_are_checked():
    assert 'fallen_zone' not in TrailerConfig().to_json()
    assert TrailerConfig.from_json(SPILL.to_json()) == SPILL
    assert TrailerConfig(fallen_zone=1.6).digest() != TrailerConfig().digest()
    plain = generate_trailer(3, 200)
    assert generate_trailer(3, 200, TrailerConfig(fallen_zone=1.2, fallen_stacked=0.0)).digest() \
        == plain.digest()
    assert not (plain.fallen & (box_aabbs(plain.sizes, plain.positions,
                                          plain.orientations)[0][:, 2] > 0.01)).any()
    for bad, match in (({'fallen_zone': float('nan')}, 'fallen_zone'),
                       ({'fallen_stacked': 0.9}, 'fallen_stacked'),
                       ({'fallen_max': 0}, 'fallen_max')):
        with pytest.raises(ValueError, match=match):
            generate_trailer(0, 100, TrailerConfig(**bad))


def test_simulate_without_commit_leaves_state_unchanged(sim):
    s0 = sim.state_id
    digest, world = sim.state_digest(), sim.world_digest()
    for a in range(len(sim.action_names)):
        o = sim.simulate(s0, a)
        assert not o.committed and o.next_state_id != s0
    assert sim.state_id == s0
    assert sim.state_digest() == digest
    assert sim.world_digest() == world


def test_replay_gives_same_outcome_and_state(sim):
    s0 = sim.state_id
    a = sim.simulate(s0, 0)
    digest_a = sim.state_digest(a.next_state_id)
    # Another simulator, its world moved off s0 by another action first, runs it again.
    other = TrailerSimulator(n_boxes=N, seed=7)
    try:
        assert other.load_state_spec(sim.state_spec(s0)) == s0
        other.simulate(s0, 1)
        runs = other.physics_runs
        b = other.simulate(s0, 0)
        assert other.physics_runs == runs + 1                # really re-run, not looked up
        assert (a.reward, a.boxes_unloaded, a.boxes_dropped, a.damage, a.next_state_id) == \
            (b.reward, b.boxes_unloaded, b.boxes_dropped, b.damage, b.next_state_id)
        assert other.state_digest(b.next_state_id) == digest_a
    finally:
        other.close()


def test_a_trial_asked_again_reuses_its_run(sim):
    s0 = sim.state_id
    first = sim.simulate(s0, 1)
    runs = sim.physics_runs
    again = sim.simulate(s0, 1)
    assert sim.physics_runs == runs and not again.committed and sim.state_id == s0
    assert again.to_dict() | {'wall_seconds': 0} == first.to_dict() | {'wall_seconds': 0}


def test_replay_in_another_process_via_state_spec(sim):
    s0 = sim.state_id
    first = sim.simulate(s0, 1, commit=True)
    try:
        s1 = sim.state_id
        spec = sim.state_spec(s1)
        here = sim.simulate(s1, 0)
        code = ('import json\nfrom sim_bridge.trailer_sim import TrailerSimulator\n'
                's = TrailerSimulator(n_boxes=10, seed=123)\n'
                f'sid = s.load_state_spec({spec!r})\n'
                'o = s.simulate(sid, 0)\n'
                'print(json.dumps([sid, s.state_digest(sid), o.to_dict(), '
                's.state_digest(o.next_state_id)]))')
        sid, digest, out, next_digest = run_python(code)
        assert sid == s1 and digest == sim.state_digest(s1)
        for k in ('reward', 'boxes_unloaded', 'boxes_dropped', 'damage', 'next_state_id',
                  'trailer_empty'):
            assert out[k] == getattr(here, k), k
        assert next_digest == sim.state_digest(here.next_state_id)
    finally:
        assert first.committed


def test_commit_after_trial_reuses_the_recorded_result():
    s = TrailerSimulator(n_boxes=N, seed=3)
    tried = s.simulate(s.state_id, 0)
    runs = s.physics_runs
    done = s.simulate(s.state_id, 0, commit=True)
    assert s.physics_runs == runs and done.committed
    assert s.state_id == tried.next_state_id == done.next_state_id
    assert (done.reward, done.boxes_unloaded) == (tried.reward, tried.boxes_unloaded)
    untried = s.simulate(s.state_id, 1, commit=True)        # no trial: runs the physics
    assert s.physics_runs == runs + 1 and s.state_id == untried.next_state_id


def test_state_ids_are_history_hashes_and_lru_is_bounded():
    s = TrailerSimulator(n_boxes=N, seed=3, cache_states=3)
    root = s.state_id
    spec = s.state_spec(root)
    for _ in range(4):
        s.simulate(s.state_id, 0, commit=True)
    with pytest.raises(ValueError, match='unknown state id'):
        s.simulate(root, 0)
    assert s.load_state_spec(spec) == root
    o = s.simulate(root, 0)
    assert o.state_id == root


def test_settled_pile_stays_put_over_two_seconds_idle():
    s = TrailerSimulator(n_boxes=150, seed=11)
    rec = s.record()
    w = World(s.trailer())
    w.build(rec)
    w.step(int(round(2.0 / w.cfg.time_step)))
    after = w.capture()
    w.close()
    drift = np.linalg.norm(after.positions - rec.positions, axis=1)
    assert drift.max() < 0.03, f'max drift {drift.max():.4f} m'
    assert np.median(drift) < 0.003


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_pick_unloads_a_box_from_a_normal_wall(seed):
    s = TrailerSimulator(n_boxes=120, seed=seed)
    f = s.features()
    assert f.pick_valid and f.ehcpbu > 0
    o = s.simulate(s.state_id, s.action_names.index('pick'))
    assert o.boxes_unloaded >= 1
    assert s.n_boxes_remaining == 120
    assert 0.0 <= o.reward <= 1.0


def test_sweep_unloads_the_floor_boxes_in_reach():
    for seed in range(3):
        s = TrailerSimulator(n_boxes=120, seed=seed)
        t, rec = s.trailer(), s.record()
        lo, _ = box_aabbs(t.sizes[rec.ids], rec.positions, rec.orientations)
        front = lo[:, 1].min() - 0.05
        reach = parse_action('sweep').reach
        in_reach = set(rec.ids[t.fallen[rec.ids] & (lo[:, 1] < front + reach - 0.1)].tolist())
        assert in_reach, 'this trailer has no fallen box in reach'
        o = s.simulate(s.state_id, s.action_names.index('sweep'))
        left = set(s.record(o.next_state_id).ids.tolist())
        assert not (in_reach & left), f'seed {seed}: floor boxes {in_reach & left} stayed'
        assert o.boxes_unloaded >= len(in_reach)


def test_trailer_is_emptied_by_repeated_actions():
    s = TrailerSimulator(n_boxes=25, seed=5)
    assert isinstance(s, Simulator) and isinstance(s, PhysicsCount)
    steps = 0
    while not s.done:
        assert steps < 3 * 25, f'{s.n_boxes_remaining} boxes left after {steps} actions'
        outs = [s.simulate(s.state_id, a) for a in range(len(s.action_names))]
        for o in outs:           # every run passes the check an adopted outcome must pass
            ActionResult(o.boxes_unloaded, o.boxes_dropped, o.damage, steps=0).check(
                s.record(o.state_id).n_boxes, s.record(o.next_state_id).n_boxes)
        best = max(range(len(outs)), key=lambda a: (outs[a].reward, -a))
        last = s.simulate(s.state_id, best, commit=True)
        check_record(s.record(), s.trailer())      # every state passes the snapshot check
        steps += 1
    assert last.trailer_empty and s.n_boxes_remaining == 0
    assert s.physics_runs == steps * len(s.action_names)      # every commit reused its trial
    assert s.features().ehcpbu == 0.0 and not s.features().pick_valid


def test_parametrised_action_set():
    names = ('pick', 'sweep', 'pick_low', 'pick@1.5', 'sweep_short', 'sweep@1.4')
    s = TrailerSimulator(n_boxes=N, seed=2, actions=names)
    assert tuple(s.action_names) == names
    outs = [s.simulate(s.state_id, a) for a in range(len(names))]
    assert len({o.next_state_id for o in outs}) == len(names)
    assert all(isinstance(o, Outcome) and 0 <= o.reward <= 1 for o in outs)


def test_observe_is_the_feature_vector_of_the_voxel_grid(sim):
    x = sim.observe()
    occ, res, org = sim.voxel_grid()
    assert x.shape == (65,) and x.dtype == np.float32
    assert occ.dtype == np.uint8 and occ.shape[0] == 50 and occ.shape[2] == 54 and res == 0.05
    assert set(np.unique(occ).tolist()) <= {0, 1, 2} and (occ == 1).any() and (occ == 2).any()
    from itrs_ros.core.perception import feature_vector, features_from_grid
    np.testing.assert_array_equal(x, feature_vector(features_from_grid(occ, res, org)))


@pytest.mark.parametrize('kwargs, match', [
    ({'n_boxes': 5}, 'n_boxes'),
    ({'n_boxes': 1001}, 'n_boxes'),
    ({'n_boxes': 2.5}, 'n_boxes'),
    ({'voxel_size': float('nan')}, 'voxel_size'),
    ({'actions': ('pick', 'jump')}, 'unknown action'),
    ({'actions': ('pick@nan',)}, 'pick height'),
    ({'actions': ('sweep@-1',)}, 'sweep reach'),
    ({'actions': ('pick', 'pick')}, 'distinct'),
    ({'actions': ()}, 'actions'),
    ({'config': TrailerConfig(width=float('nan'))}, 'width'),
    ({'seed': -1}, 'seed'),
])
def test_rejects_bad_construction(kwargs, match):
    args = {'n_boxes': N, 'seed': 1}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        TrailerSimulator(**args)


def test_rejects_unknown_state_and_action(sim):
    with pytest.raises(ValueError, match='unknown state id'):
        sim.simulate(12345, 0)
    with pytest.raises(ValueError, match='action'):
        sim.simulate(sim.state_id, 2)
    with pytest.raises(ValueError, match='action'):
        sim.simulate(sim.state_id, -1)
    with pytest.raises(ValueError, match='state spec'):
        sim.load_state_spec('{"format": "other"}')
    spec = json.loads(sim.state_spec())
    spec['state_id'] += 1
    with pytest.raises(ValueError, match='history gives'):
        sim.load_state_spec(json.dumps(spec))


def hand_trailer(boxes):
    """Build a trailer of hand-placed axis-aligned boxes from (size, centre) pairs."""
    from sim_bridge.trailer import Trailer
    cfg = TrailerConfig()
    n = len(boxes)
    sizes = np.array([b[0] for b in boxes], float)
    return Trailer(seed=0, n_boxes=n, config=cfg, depth=4.0, sizes=sizes,
                   masses=sizes.prod(axis=1) * 100.0, frictions=np.full(n, 0.5),
                   type_index=np.arange(n), fallen=np.zeros(n, bool),
                   positions=np.array([b[1] for b in boxes], float),
                   orientations=np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)))


def test_pick_reaches_the_top_box_behind_a_protruding_one():
    from itrs_ros.core import perception
    from sim_bridge.actions import ActionParams, run_action
    from sim_bridge.outcome import RewardWeights
    from sim_bridge.voxels import voxelize
    from sim_bridge.world import initial_record
    # Column at x 1.0-1.5: a box 0-0.5 m high whose face is at y 2.064 (not on a voxel
    # boundary), and on it the top box; a lower box beside it stands 4 cm further out.
    t = hand_trailer([((0.5, 0.4, 0.5), (1.25, 2.264, 0.2505)),
                      ((0.5, 0.4, 0.5), (1.25, 2.264, 0.7515)),
                      ((0.5, 0.4, 0.5), (1.76, 2.224, 0.2505))])
    rec = initial_record(t)
    occ, res, org = voxelize(t.sizes, rec.positions, rec.orientations, 2.5, 4.0, 2.7, 0.05)
    pick = perception.pick_location(occ, res, org)
    assert pick.valid and pick.point[2] == pytest.approx(1.0 - perception.PLUNGER_HEIGHT / 2)
    w = World(t)
    w.build(rec)
    result = run_action(w, parse_action('pick'), pick, ActionParams(), RewardWeights())
    assert result.grabbed >= 1 and result.unloaded >= 1
    assert 1 not in w.body_of                      # the top box left the trailer
    w.close()


def test_coarser_voxels_give_the_same_feature_layout():
    s = TrailerSimulator(n_boxes=N, seed=7, voxel_size=0.1)
    occ, res, _ = s.voxel_grid()
    assert res == 0.1 and occ.shape[0] == 25 and occ.shape[2] == 27
    assert s.observe().shape == (65,) and s.features().pick_valid
    assert s.state_id != TrailerSimulator(n_boxes=N, seed=7).state_id   # other sensor, other ids


def test_modules_import_no_ros_and_perception_no_pybullet():
    loaded = run_python(
        'import json, sys\nimport itrs_ros.core.perception\n'
        'before = [m for m in sys.modules if m.startswith("pybullet")]\n'
        'import sim_bridge.trailer_sim, sim_bridge.replay, sim_bridge.oracle\n'
        'print(json.dumps([before, [m for m in sys.modules if m.split(".")[0] in '
        '("rclpy", "itrs_msgs", "rosidl_runtime_py")]]))')
    assert loaded == [[], []]


def test_state_spec_snapshot_needs_no_replay_and_outcomes_can_be_adopted():
    import json
    a = TrailerSimulator(n_boxes=30, seed=4)
    b = TrailerSimulator(n_boxes=30, seed=4)
    a.simulate(a.state_id, 0, commit=True)
    s1 = a.state_id
    before = b.physics_runs
    assert b.load_state_spec(a.state_spec(s1)) == s1
    # rebuilt, not replayed
    assert b.state_digest(s1) == a.state_digest(s1) and b.physics_runs == before
    trial = b.simulate(s1, 1)
    runs = a.physics_runs
    a.adopt_outcome(b.outcome_spec(s1, 1))
    done = a.simulate(s1, 1, commit=True)
    assert a.physics_runs == runs and (
        done.reward, done.next_state_id) == (trial.reward, trial.next_state_id)
    bad = json.loads(a.state_spec(s1))
    bad['state_id'] = s1 + 1
    with pytest.raises(ValueError, match='history gives'):
        TrailerSimulator(n_boxes=30, seed=4).load_state_spec(json.dumps(bad))
    wrong = json.loads(b.outcome_spec(s1, 1))
    wrong['action'] = 'pick'
    with pytest.raises(ValueError, match='leads to'):
        a.adopt_outcome(json.dumps(wrong))


@pytest.mark.parametrize('field, change, match', [
    ('positions', lambda v: np.where(np.arange(v.size) == 4, np.nan, v), 'positions .*not finite'),
    ('positions', lambda v: v + 1e6, 'outside the trailer'),
    ('orientations', np.zeros_like, 'no unit quaternion'),
    ('ids', lambda v: v + 1000, 'box ids outside'),
    ('ids', lambda v: np.full_like(v, v[0]), 'a box twice'),
    ('linear', lambda v: v + 1e4, 'speed over'),
], ids=['nan', 'far', 'zero_quaternion', 'unknown_id', 'twice', 'fast'])
def test_a_snapshot_that_is_no_state_of_the_trailer_is_refused_and_not_kept(field, change, match):
    a = TrailerSimulator(n_boxes=30, seed=4)
    b = TrailerSimulator(n_boxes=30, seed=4)
    try:
        a.simulate(a.state_id, 0, commit=True)
        s1 = a.state_id
        with pytest.raises(ValueError, match=match):
            b.load_state_spec(tampered_spec(a.state_spec(s1), field, change))
        with pytest.raises(ValueError, match='unknown state id'):
            b.simulate(s1, 1)                  # nothing of the bad snapshot was kept
        assert b.load_state_spec(a.state_spec(s1)) == s1
        assert b.simulate(s1, 1).to_dict() | {'wall_seconds': 0} == \
            a.simulate(s1, 1).to_dict() | {'wall_seconds': 0}
    finally:
        a.close()
        b.close()


@pytest.mark.parametrize('field, value, match', [
    ('damage', float('nan'), 'damage must be finite'),
    ('unloaded', -5, 'unloaded must be an integer >= 0'),
    ('unloaded', 10**6, 'but 28 are left'),
    ('dropped', 'x', 'dropped must be an integer'),
    ('pick_point', [0.0, float('inf'), 1.0], 'pick_point must be 3 finite'),
], ids=['nan_damage', 'negative', 'more_than_there_are', 'not_a_number', 'inf_pick_point'])
def test_an_adopted_outcome_that_no_run_could_give_is_refused(field, value, match):
    import json
    a = TrailerSimulator(n_boxes=30, seed=4)
    b = TrailerSimulator(n_boxes=30, seed=4)
    try:
        s0 = a.state_id
        b.load_state_spec(a.state_spec(s0))
        ran = b.simulate(s0, 1)
        assert ran.boxes_unloaded + ran.boxes_dropped == 2        # 28 of 30 boxes left
        spec = json.loads(b.outcome_spec(s0, 1))
        spec['result'][field] = value
        with pytest.raises(ValueError, match=match):
            a.adopt_outcome(json.dumps(spec))
        runs = a.physics_runs
        assert a.simulate(s0, 1).to_dict() | {'wall_seconds': 0} == \
            ran.to_dict() | {'wall_seconds': 0}
        assert a.physics_runs == runs + 1          # run here: nothing was adopted
    finally:
        a.close()
        b.close()


def test_the_mirrored_trailer_has_the_mirrored_feature_vector(sim):
    # The reward model's symmetry (perception.MIRROR) read off a real trailer: the grid
    # reversed along x gives the depth map with each row reversed, and the same EHCPBU
    # (a pick tied between the two sides of the centre line could move it; not here).
    from itrs_ros.core.perception import feature_vector, features_from_grid, MIRROR
    occ, res, org = sim.voxel_grid()
    x = feature_vector(features_from_grid(occ, res, org))
    mirrored = feature_vector(features_from_grid(occ[::-1].copy(), res, org))
    np.testing.assert_array_equal(mirrored[:64], x[MIRROR][:64])
    assert not np.array_equal(x[:64], x[MIRROR][:64])   # the pile is not symmetric itself
    assert x[64] > 0 and mirrored[64] == pytest.approx(x[64])
    assert sorted(MIRROR.tolist()) == list(range(65)) and np.array_equal(MIRROR[MIRROR],
                                                                         np.arange(65))

"""Pictures: PyBullet CPU renders of box states, the learning curve, the tree as a picture."""

from itrs_ros.tools.pictures import learning_curve, tree_picture
from itrs_ros.tools.policy_view import bit_meaning, tree_text
from itrs_ros.tools.render import BoxFrame, BoxRenderer, pick_frames
import numpy as np
import pytest


@pytest.fixture(scope='module')
def trailer_frame():
    from sim_bridge.trailer_sim import TrailerSimulator
    sim = TrailerSimulator(n_boxes=60, seed=2)
    sim.reset(2)
    record, sizes = sim.record(), sim.trailer().sizes
    sim.close()
    return BoxFrame(0, record.ids, record.positions, record.orientations, sizes[record.ids])


def test_render_shows_the_boxes_and_changes_as_they_leave(trailer_frame):
    renderer = BoxRenderer(160, 120)
    try:
        full = renderer.render(trailer_frame)
        keep = slice(0, len(trailer_frame.ids) // 3)
        f = trailer_frame
        fewer = renderer.render(BoxFrame(0, f.ids[keep], f.positions[keep], f.orientations[keep],
                                         f.sizes[keep]))
        empty = renderer.render(BoxFrame(0, np.zeros(0, np.int64), np.zeros((0, 3)),
                                         np.zeros((0, 4)), np.zeros((0, 3))))
    finally:
        renderer.close()
    assert full.shape == (120, 160, 3) and full.dtype == np.uint8

    def cardboard(img):    # brownish pixels: red > green > blue
        r, g, b = (img[..., i].astype(int) for i in range(3))
        return int(((r > g + 10) & (g > b + 10)).sum())
    assert cardboard(full) > cardboard(fewer) > cardboard(empty) == 0


def test_pick_frames_spreads_and_keeps_the_ends():
    assert pick_frames(100, 5) == [0, 25, 50, 74, 99]
    assert pick_frames(3, 10) == [0, 1, 2]
    assert pick_frames(0, 4) == []


def _policy(binariser_kind):
    from itrs_ros.core.binarisers import ThermometerBinariser
    from itrs_ros.core.policy import Policy
    from itrs_ros.core.tree import fit

    rng = np.random.default_rng(0)
    X = rng.random((200, 65)).astype(np.float32)
    R = np.stack([X[:, 3], 1.0 - X[:, 3]], axis=1)
    if binariser_kind == 'encoder':
        from itrs_ros.core.encoder import EncoderBinariser
        binariser = EncoderBinariser(m=4, epochs=5).fit(X, R, seed=0)
    elif binariser_kind == 'reward_bits':
        from itrs_ros.core.binarisers import RewardBitsBinariser
        binariser = RewardBitsBinariser(lam=1.0, levels=3).fit(X, R)
    else:
        binariser = ThermometerBinariser(levels=2).fit(X)
    tree = fit(binariser.encode(X), R, lam=0.0005, max_depth=2)
    return Policy(tree, binariser, ('pick', 'sweep'), t=200, epsilon=0.35, delta=0.05)


def test_encoder_bit_is_shown_as_its_weights_on_the_raw_depth_grid():
    policy = _policy('encoder')
    b = policy.binariser
    meaning = bit_meaning(b, 2)
    w = b.net.fc1.weight.detach().numpy()[2] / np.asarray(b.x_scale).reshape(-1)
    assert meaning.depth_weights.shape == (8, 8)
    assert np.allclose(meaning.depth_weights.reshape(-1), w[:64], rtol=1e-5)
    assert meaning.ehcpbu_weight == pytest.approx(float(w[64]), rel=1e-5)
    # the bit is exactly the sign of the raw-input form
    x = np.random.default_rng(5).random((20, 65)).astype(np.float32)
    raw = x @ w + meaning.bias
    assert np.array_equal((raw > 0).astype(np.uint8), b.encode(x)[:, 2])


def test_reward_bit_is_shown_as_its_weights_on_the_raw_depth_grid():
    b = _policy('reward_bits').binariser
    x = np.random.default_rng(6).random((40, 65)).astype(np.float32)
    for bit in range(b.m):
        meaning = bit_meaning(b, bit)
        w = np.r_[meaning.depth_weights.reshape(-1), meaning.ehcpbu_weight]
        raw = x.astype(float) @ w + meaning.bias
        assert np.array_equal((raw > 0).astype(np.uint8), b.encode(x)[:, bit])
        assert meaning.text.startswith('predicted r[a')


@pytest.mark.parametrize('kind', ['thermometer', 'encoder', 'reward_bits'])
def test_tree_picture_and_text_cover_every_leaf(kind, tmp_path):
    policy = _policy(kind)
    text = tree_text(policy)
    assert sum(ln.strip().startswith('leaf ') for ln in text.splitlines()) == policy.tree.n_leaves
    path = tree_picture(policy, tmp_path / 'tree.png')
    assert path.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n' and path.stat().st_size > 5000


def test_learning_curve_is_drawn_and_rejects_no_points(tmp_path):
    path = learning_curve([(10, 70.0), (40, 85.0)], tmp_path / 'curve.png', naive_runs=120,
                          constant={'pick': 80.0, 'sweep': 60.0})
    assert path.read_bytes()[:4] == b'\x89PNG'
    with pytest.raises(ValueError, match='no learning-curve points'):
        learning_curve([], tmp_path / 'none.png')


def test_run_pictures_score_every_snapshot_and_report_what_failed(tmp_path):
    from itrs_ros.core.itrs import evaluate
    from itrs_ros.tools.pictures import (curve_points, save_held_out, snapshot_policy,
                                         write_run_pictures)

    policy = _policy('thermometer')
    path = tmp_path / 'policy.json'
    policy.save_atomic(path)
    snapshot_policy(path, 40)
    snapshot_policy(path, 120)
    rng = np.random.default_rng(9)
    X = rng.random((30, 65)).astype(np.float32)
    R = np.stack([X[:, 3], 1.0 - X[:, 3]], axis=1)
    save_held_out(path, X, R)
    expected = evaluate(lambda xs: np.array([policy.decide(x).action for x in xs]), X,
                        R).reward_pct
    assert curve_points(tmp_path) == [(40, pytest.approx(expected)),
                                      (120, pytest.approx(expected))]
    summary = {'training': {'naive_simulations': 300, 'policy_path': str(path)},
               'held_out': {'always_reward_pct': {'pick': 70.0, 'sweep': 60.0}},
               'episode': {'bag': {'bag': str(tmp_path / 'no_bag')}}}
    written = write_run_pictures(tmp_path, summary)
    assert (tmp_path / 'pictures' / 'learning_curve.png').is_file()
    assert (tmp_path / 'pictures' / 'tree.png').is_file()
    assert set(written['errors']) == {'episode'} and 'no_bag' in written['errors']['episode']

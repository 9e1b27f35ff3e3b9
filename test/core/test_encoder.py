"""Tests of the maps Psi: EncoderNet, thermometer and identity binarisers."""

from itrs_ros.core.binarisers import (
    IdentityBinariser, load_binariser, make_binariser, ThermometerBinariser
)
from itrs_ros.core.encoder import EncoderBinariser, masked_mse
import numpy as np
import pytest
import torch


def _data(N=300, seed=0, missing=0.4):
    rng = np.random.default_rng(seed)
    X = np.c_[rng.random((N, 64)), rng.gamma(2.0, 2.0, N)]     # depth map + EHCPBU
    pick = np.clip(X[:, 64] / 8.0, 0, 1)
    sweep = X[:, 56:64].mean(axis=1)                           # bottom row of the map
    R = np.clip(np.c_[pick, sweep] + rng.normal(0, 0.05, (N, 2)), 0, 1)
    R[rng.random(R.shape) < missing] = np.nan
    R[np.isnan(R).all(axis=1), 0] = pick[np.isnan(R).all(axis=1)]
    return X, R


def test_same_seed_gives_identical_weights_and_features():
    X, R = _data()
    a = EncoderBinariser(m=8, epochs=30).fit(X, R, seed=4)
    b = EncoderBinariser(m=8, epochs=30).fit(X, R, seed=4)
    for (ka, va), (kb, vb) in zip(a.net.state_dict().items(), b.net.state_dict().items()):
        assert ka == kb and torch.equal(va, vb)
    fa = a.encode(X)
    assert fa.dtype == np.uint8 and fa.shape == (300, 8)
    np.testing.assert_array_equal(fa, b.encode(X))
    c = EncoderBinariser(m=8, epochs=30).fit(X, R, seed=5)
    assert not torch.equal(a.net.fc1.weight, c.net.fc1.weight)


def test_training_does_not_touch_the_global_rng():
    X, R = _data(N=50)
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    EncoderBinariser(m=4, epochs=2).fit(X, R, seed=0)
    assert torch.equal(torch.rand(3), expected)


def test_unobserved_rewards_do_not_change_the_result():
    X, R = _data()
    mask = ~np.isnan(R)
    filled_a = np.where(mask, R, 0.0)
    filled_b = np.where(mask, R, 1.0)          # different values where unobserved
    a = EncoderBinariser(m=8, epochs=20).fit(X, filled_a, seed=1, mask=mask)
    b = EncoderBinariser(m=8, epochs=20).fit(X, filled_b, seed=1, mask=mask)
    c = EncoderBinariser(m=8, epochs=20).fit(X, R, seed=1)          # NaN = unobserved
    for other in (b, c):
        for va, vb in zip(a.net.state_dict().values(), other.net.state_dict().values()):
            assert torch.equal(va, vb)
    # ... whereas changing an observed entry does change the weights.
    R2 = R.copy()
    i, j = np.argwhere(mask)[0]
    R2[i, j] = 1.0 - R2[i, j]
    d = EncoderBinariser(m=8, epochs=20).fit(X, R2, seed=1)
    assert not torch.equal(a.net.fc1.weight, d.net.fc1.weight)


def test_masked_mse_ignores_masked_entries():
    pred = torch.tensor([[0.5, 0.5]])
    loss = masked_mse(pred, torch.tensor([[1.0, 123.0]]), torch.tensor([[1.0, 0.0]]))
    assert float(loss) == pytest.approx(0.25)


def test_encoder_learns_features_that_predict_rewards():
    X, R = _data(N=600, missing=0.3)
    enc = EncoderBinariser(m=8, epochs=150).fit(X, R, seed=0)
    obs = ~np.isnan(R)
    base = np.nanmean(R, axis=0)
    mse_const = np.mean(((R - base) ** 2)[obs])
    mse = np.mean(((enc.predict_rewards(X) - R) ** 2)[obs])
    assert mse < 0.5 * mse_const            # the binary code carries the reward signal


def test_encoder_save_load_round_trip(tmp_path):
    X, R = _data(N=80)
    enc = EncoderBinariser(m=6, hidden=(10, 5), epochs=5).fit(X, R, seed=2)
    enc.save(tmp_path / 'enc.pt')
    back = load_binariser(tmp_path / 'enc.pt')
    assert isinstance(back, EncoderBinariser) and back.config == enc.config
    np.testing.assert_array_equal(back.encode(X), enc.encode(X))
    np.testing.assert_allclose(back.predict_rewards(X), enc.predict_rewards(X))


def test_accepts_any_input_width_and_checks_it():
    X, R = _data(N=40)
    enc = EncoderBinariser(m=3, epochs=2).fit(X[:, :10], R, seed=0)
    assert enc.encode(X[:, :10]).shape == (40, 3)
    with pytest.raises(ValueError, match='10 columns'):
        enc.encode(X)
    with pytest.raises(RuntimeError, match='not fitted'):
        EncoderBinariser().encode(X)
    with pytest.raises(ValueError, match='R'):
        EncoderBinariser().fit(X, R * 2)


def test_thermometer_levels_and_quantiles(tmp_path):
    X = np.array([[0.1, 5.0], [0.4, 1.0], [0.6, 3.0], [0.9, 2.0]])
    th = ThermometerBinariser(levels=[0.25, 0.5, 0.75], mode='levels').fit(X)
    bits = th.encode(X)
    assert th.m == 6
    np.testing.assert_array_equal(bits[0], [0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(bits[2], [1, 1, 0, 1, 1, 1])
    q = ThermometerBinariser(levels=1).fit(X)          # the median of each column
    np.testing.assert_array_equal(q.encode(X), [[0, 1], [0, 0], [1, 1], [1, 0]])
    q.save(tmp_path / 't.json')
    back = load_binariser(tmp_path / 't.json')
    assert isinstance(back, ThermometerBinariser)
    np.testing.assert_array_equal(back.encode(X), q.encode(X))


def test_identity_passes_binary_inputs_and_refuses_others(tmp_path):
    X = np.array([[0, 1, 1], [1, 0, 0]], dtype=float)
    ident = make_binariser('identity').fit(X)
    np.testing.assert_array_equal(ident.encode(X), X.astype(np.uint8))
    with pytest.raises(ValueError, match='binary'):
        ident.encode(X + 0.5)
    ident.save(tmp_path / 'i.json')
    assert isinstance(load_binariser(tmp_path / 'i.json'), IdentityBinariser)
    with pytest.raises(ValueError, match='binariser'):
        make_binariser('pca')

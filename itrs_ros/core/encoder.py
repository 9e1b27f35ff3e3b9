"""
The paper's EncoderNet as a map Psi.

See section VI.A, section VII "Input Features" and the encoder figure:
FC1 (d -> m) -> squashing -> FC2 -> ... -> n reward predictions,
trained on the observed rewards only (masked MSE over the non-NaN entries of R); the
binary features are FC1's output thresholded at 0 (sigmoid 0.5). x is the 8x8 depth
map row-major (64 values in [0, 1]) followed by EHCPBU >= 0, but any width d works.

The only core module that imports torch; the fixed maps are in ``binarisers``.
No ROS imports.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
import math
import os
from typing import Any, Sequence

from itrs_ros.core.binarisers import _as_matrix, _as_rewards, ENCODER_FORMAT, FORMAT_VERSION
import numpy as np
import torch
from torch import nn


# ------------------------------------------------------------------------- EncoderNet


@dataclass(frozen=True)
class EncoderConfig:
    """Shape and training settings of an :class:`EncoderNet`."""

    m: int = 16                       # binary features = width of FC1
    hidden: tuple[int, ...] = (32,)   # widths of FC2.. before the output layer
    epochs: int = 200
    lr: float = 1e-2
    weight_decay: float = 1e-4
    batch_size: int = 256
    straight_through: bool = True     # train the head on the thresholded bits


class EncoderNet(nn.Module):
    """
    FC1 (d -> m) -> sigmoid -> [FC -> ReLU]* -> FC -> sigmoid: n predicted rewards.

    With ``straight_through`` the layers after FC1 see the hard bits (z > 0) in the
    forward pass and the sigmoid's gradient in the backward pass, so the head learns to
    predict rewards from exactly the features the tree will get.
    """

    def __init__(self, d: int, n: int, m: int, hidden: Sequence[int] = (32,),
                 straight_through: bool = True) -> None:
        super().__init__()
        self.fc1 = nn.Linear(d, m)
        layers: list[nn.Module] = []
        width = m
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, n))
        self.head = nn.Sequential(*layers)
        self.straight_through = straight_through

    def code(self, x: torch.Tensor) -> torch.Tensor:
        """FC1 pre-activations z; the binary feature is z > 0."""
        return self.fc1(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        z = self.fc1(x)
        h = torch.sigmoid(z)
        if self.straight_through:
            h = (z > 0).to(h.dtype) + h - h.detach()
        return torch.sigmoid(self.head(h))


def masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """
    Mean squared error over the observed entries only (mask == 1).

    Unobserved targets are multiplied by 0 and must be finite (callers put 0 there), so
    neither their value nor their gradient reaches the weights.
    """
    n_obs = mask.sum().clamp_min(1.0)
    return (mask * (pred - target) ** 2).sum() / n_obs


class EncoderBinariser:
    """The learned map Psi: a trained EncoderNet whose FC1 output is thresholded."""

    kind = 'encoder'

    def __init__(self, m: int = 16, hidden: Sequence[int] = (32,), epochs: int = 200,
                 lr: float = 1e-2, weight_decay: float = 1e-4, batch_size: int = 256,
                 straight_through: bool = True) -> None:
        if m < 1:
            raise ValueError(f'm must be >= 1, got {m!r}')
        if epochs < 0:
            raise ValueError(f'epochs must be >= 0, got {epochs!r}')
        if batch_size < 1:
            raise ValueError(f'batch_size must be >= 1, got {batch_size!r}')
        self.config = EncoderConfig(m=int(m), hidden=tuple(int(h) for h in hidden),
                                    epochs=int(epochs), lr=float(lr),
                                    weight_decay=float(weight_decay),
                                    batch_size=int(batch_size),
                                    straight_through=bool(straight_through))
        self.net: EncoderNet | None = None
        self.x_mean: np.ndarray | None = None
        self.x_scale: np.ndarray | None = None
        self.seed: int | None = None
        self.final_loss: float = math.nan

    @property
    def m(self) -> int:
        return self.config.m

    @property
    def fitted(self) -> bool:
        return self.net is not None

    def fit(self, X: Any, R: Any, seed: int = 0, epochs: int | None = None,
            mask: Any = None) -> 'EncoderBinariser':
        """
        Train on (X, R).

        Only entries of R that are not NaN (and where ``mask`` is true, if given) enter
        the loss. Same seed and data give identical weights.
        """
        X = _as_matrix(X)
        R = _as_rewards(R, X.shape[0])
        observed = ~np.isnan(R)
        if mask is not None:
            mask = np.asarray(mask, dtype=bool)
            if mask.shape != R.shape:
                raise ValueError(f'mask must have shape {R.shape}, got {mask.shape}')
            observed &= mask
        cfg = self.config
        epochs = cfg.epochs if epochs is None else int(epochs)
        N, d = X.shape
        n = R.shape[1]
        # Standardise inputs (EHCPBU is a box count, the depth map is in [0, 1]).
        self.x_mean = X.mean(axis=0)
        std = X.std(axis=0)
        self.x_scale = np.where(std > 1e-12, std, 1.0)
        xs = torch.as_tensor((X - self.x_mean) / self.x_scale, dtype=torch.float32)
        target = torch.as_tensor(np.where(observed, R, 0.0), dtype=torch.float32)
        obs_t = torch.as_tensor(observed, dtype=torch.float32)
        self.seed = int(seed)
        gen = torch.Generator().manual_seed(self.seed)
        # fork_rng: building the net must not consume (or depend on) the global RNG.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            net = EncoderNet(d, n, cfg.m, cfg.hidden, cfg.straight_through)
        opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        bs = min(cfg.batch_size, max(N, 1))
        loss_v = math.nan
        threads = torch.get_num_threads()
        torch.set_num_threads(1)   # one thread: reductions in a fixed order, reproducible
        try:
            net.train()
            for _ in range(epochs if N else 0):
                order = torch.randperm(N, generator=gen)
                for start in range(0, N, bs):
                    idx = order[start:start + bs]
                    opt.zero_grad()
                    loss = masked_mse(net(xs[idx]), target[idx], obs_t[idx])
                    loss.backward()
                    opt.step()
            net.eval()
            with torch.no_grad():
                loss_v = float(masked_mse(net(xs), target, obs_t)) if N else math.nan
        finally:
            torch.set_num_threads(threads)
        self.net = net
        self.final_loss = loss_v
        return self

    def _require(self) -> EncoderNet:
        if self.net is None:
            raise RuntimeError('EncoderBinariser is not fitted: call fit() or load()')
        return self.net

    def _inputs(self, X: Any) -> torch.Tensor:
        net = self._require()
        X = _as_matrix(X, width=net.fc1.in_features)
        return torch.as_tensor((X - self.x_mean) / self.x_scale, dtype=torch.float32)

    def encode(self, X: Any) -> np.ndarray:
        """Binary features (N, m) uint8: FC1's output thresholded at 0."""
        net = self._require()
        with torch.no_grad():
            return (net.code(self._inputs(X)) > 0).numpy().astype(np.uint8)

    def predict_rewards(self, X: Any) -> np.ndarray:
        """Return the network's reward predictions (N, n), from the thresholded features."""
        net = self._require()
        with torch.no_grad():
            return net(self._inputs(X)).numpy().astype(float)

    def save(self, path: str | os.PathLike) -> None:
        net = self._require()
        torch.save({
            'format': ENCODER_FORMAT, 'version': FORMAT_VERSION,
            'config': asdict(self.config), 'd': net.fc1.in_features,
            'n': net.head[-1].out_features, 'seed': self.seed, 'final_loss': self.final_loss,
            'x_mean': torch.as_tensor(self.x_mean), 'x_scale': torch.as_tensor(self.x_scale),
            'state_dict': net.state_dict(),
        }, os.fspath(path))

    @classmethod
    def load(cls, path: str | os.PathLike) -> 'EncoderBinariser':
        blob = torch.load(os.fspath(path), map_location='cpu', weights_only=True)
        if not isinstance(blob, dict) or blob.get('format') != ENCODER_FORMAT:
            raise ValueError(f'path {os.fspath(path)!r} is not an encoder file')
        if blob.get('version') != FORMAT_VERSION:
            raise ValueError(f'path {os.fspath(path)!r}: encoder format version '
                             f'{blob.get("version")!r}, this code reads {FORMAT_VERSION}')
        cfg = dict(blob['config'])
        cfg['hidden'] = tuple(cfg['hidden'])
        out = cls(**cfg)
        net = EncoderNet(int(blob['d']), int(blob['n']), out.config.m, out.config.hidden,
                         out.config.straight_through)
        net.load_state_dict(blob['state_dict'])
        net.eval()
        out.net = net
        out.x_mean = blob['x_mean'].numpy().astype(float)
        out.x_scale = blob['x_scale'].numpy().astype(float)
        out.seed = blob['seed']
        out.final_loss = float(blob['final_loss'])
        return out

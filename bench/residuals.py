r"""
What one run on a state can say about its other actions: the reward model's residuals.

The policy's reward model (``reward_model`` with ``policy_config(ITRSConfig())``) is
fitted on every complete state of ``data/standard.sqlite`` but one trailer's, and its
residuals are taken on that trailer, for each trailer in turn. The table prints the
correlation of the actions' leave-one-trailer-out residuals, each action's residual
sd, and the share of its residual variance that the trailers' means hold. A state's
one run says something about the noise of another action only as far as their
residuals correlate; a trailer effect would be a share well above the 1 / (states a
trailer) that chance gives. A second table gives each action's residual correlation
between a state and the state ``lag`` actions later on the same trailer: neighbouring
states share part of their noise, so a state's run says something of the same action
on the states next to it.

Example::

    python -m bench.residuals

No ROS imports.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from bench import experiments_common as ec
from itrs_ros.core.itrs import ITRSConfig, policy_config
from itrs_ros.core.itrs.trainer import reward_model
import numpy as np


def leave_one_trailer_out(X: np.ndarray, R: np.ndarray, trailer: np.ndarray,
                          cfg: ITRSConfig) -> np.ndarray:
    """Return the residuals of each trailer's states under the model fitted without it."""
    out = np.full_like(R, np.nan)
    for e in np.unique(trailer):
        held = trailer == e
        out[held] = R[held] - reward_model(X[~held], R[~held], cfg).predict(X[held])
    return out


def trailer_share(res: np.ndarray, trailer: np.ndarray) -> np.ndarray:
    """Return each column's share of variance held by the trailers' means (n,)."""
    centred = res - res.mean(axis=0)
    means = np.zeros_like(centred)
    for e in np.unique(trailer):
        held = trailer == e
        means[held] = centred[held].mean(axis=0)
    return (means ** 2).sum(axis=0) / (centred ** 2).sum(axis=0)


def lag_correlation(res: np.ndarray, trailer: np.ndarray, rows: np.ndarray,
                    lag: int) -> np.ndarray:
    """
    Return each column's correlation between a state's residual and the one ``lag`` later.

    ``rows`` are the states' rows in the table, where a trailer's states follow one
    another in the order they were met; a pair counts only where both are there.
    """
    ok = (trailer[lag:] == trailer[:-lag]) & (rows[lag:] - rows[:-lag] == lag)
    return np.array([np.corrcoef(res[lag:][ok, a], res[:-lag][ok, a])[0, 1]
                     for a in range(res.shape[1])])


def main(argv=None) -> int:
    """Print the residual correlations, sds and trailer shares, and those between neighbours."""
    ap = argparse.ArgumentParser(description=__doc__.strip().split('\n\n')[0])
    ap.add_argument('--table', default=os.path.join(ec.ROOT, 'data', 'standard.sqlite'))
    args = ap.parse_args(argv)
    ec.limit_threads()
    t0 = time.perf_counter()
    table = ec.load_table(args.table)
    rows = ec.complete_rows(table)
    X, R = table.features[rows].astype(float), table.reward[rows].astype(float)
    trailer = table.episode[rows]
    res = leave_one_trailer_out(X, R, trailer, policy_config(ITRSConfig()))
    corr = np.corrcoef(res, rowvar=False)
    share = trailer_share(res, trailer)
    names, trailers = table.action_names, np.unique(trailer).size
    print(f'# {rows.size} complete states, {trailers} trailers left out one '
          f'at a time; chance share {trailers / rows.size:.3f}; '
          f'{time.perf_counter() - t0:.0f} s')
    body = [[a] + [f'{corr[i, j]:+.2f}' for j in range(len(names))]
            + [f'{res[:, i].std():.3f}', f'{share[i]:.3f}'] for i, a in enumerate(names)]
    print(ec.markdown_table(['residual of'] + list(names) + ['sd', 'trailer share'], body))
    print('\n# the same action on the same trailer, that many states later')
    lags = [1, 2, 3, 5, 10]
    body = [[f'{lag}'] + [f'{c:+.2f}' for c in lag_correlation(res, trailer, rows, lag)]
            for lag in lags]
    print(ec.markdown_table(['states later'] + list(names), body))
    return 0


if __name__ == '__main__':
    sys.exit(main())

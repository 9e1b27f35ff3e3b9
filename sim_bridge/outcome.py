"""
The reward of one action, R(s, a) in [0, 1].

    R = w_u * (1 - exp(-unloaded / u0))
      + w_d * exp(-dropped / d0)
      + w_g * exp(-damage / g0)

with the default weights ``w_u = 0.6, w_d = 0.25, w_g = 0.15`` (they sum to 1, so
R is in [0, 1]) and scales ``u0 = 3`` boxes, ``d0 = 2`` boxes, ``g0 = 4`` m/s.

* ``unloaded``: boxes the action delivered onto the robot (PICK: grabbed boxes pulled
  past the robot's front; SWEEP: boxes the rollers carried past it).
* ``dropped``: boxes whose centre fell more than ``drop_height`` (0.15 m) below where
  it started during the action.
* ``damage``: the sum over boxes of the peak speed above ``damage_speed`` (2 m/s,
  the speed of a ~0.2 m free fall), in m/s: a proxy for impacts that damage boxes.

The unload term saturates (3 boxes give 0.38 of 0.6, 6 give 0.52), so one good pick
beats a harmful sweep, and an action that achieves nothing scores 0.4, below any
action that unloads a box without harm. The weights are a :class:`RewardWeights`.
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np


@dataclass(frozen=True)
class RewardWeights:
    unload: float = 0.6
    drop: float = 0.25
    damage: float = 0.15
    unload_scale: float = 3.0       # boxes
    drop_scale: float = 2.0         # boxes
    damage_scale: float = 4.0       # m/s
    drop_height: float = 0.15       # m
    damage_speed: float = 2.0       # m/s

    def validate(self) -> None:
        for name, v in self.__dict__.items():
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f'RewardWeights.{name} must be finite and >= 0, got {v!r}')
        for name in ('unload_scale', 'drop_scale', 'damage_scale'):
            if getattr(self, name) <= 0:
                raise ValueError(f'RewardWeights.{name} must be > 0, got {getattr(self, name)!r}')
        if abs(self.unload + self.drop + self.damage - 1.0) > 1e-9:
            raise ValueError('RewardWeights unload + drop + damage must sum to 1, got '
                             f'{self.unload + self.drop + self.damage!r}')


def reward(unloaded: int, dropped: int, damage: float,
           w: RewardWeights = RewardWeights()) -> float:
    """R in [0, 1] from an action's counts (see the module docstring)."""
    unload, drop, damage_term = reward_terms(unloaded, dropped, damage, w)
    return min(max(float(unload + drop + damage_term), 0.0), 1.0)


def reward_terms(unloaded, dropped, damage,
                 w: RewardWeights = RewardWeights()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """R's unload, drop and damage terms, elementwise over arrays of counts (sum: R unclipped)."""
    u = np.maximum(np.asarray(unloaded, dtype=float), 0.0)
    d = np.maximum(np.asarray(dropped, dtype=float), 0.0)
    g = np.maximum(np.asarray(damage, dtype=float), 0.0)
    return (w.unload * (1.0 - np.exp(-u / w.unload_scale)), w.drop * np.exp(-d / w.drop_scale),
            w.damage * np.exp(-g / w.damage_scale))

"""Exhaustive sequence matching (paper 4.3, Table 2): the best map window of each query window.

Every contiguous sequence of ``length`` observed trees is compared with every contiguous
sequence of ``length`` map trees inside one map row, by the sum of the individual differences
(Eq. 2 or a scalar descriptor); a sequence matches the cheapest map window. Mirrored matching
(a row driven in reverse, seen in mirrored order) pairs observation ``t + k`` with map tree
``j - k``. Used by Table 2 (:mod:`treeloc.experiments.sequences`) and by self-calibration of the
match likelihood (:mod:`treeloc.calibration`), which keeps only windows whose best match is
clearly better than any match elsewhere.

Window costs come from cumulative sums along the diagonals of the (T, M) difference matrix:
O(T M) per length, independent of the length. Memory O(T M): meant for a query of up to a few
thousand trees against a part of the map.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["WindowMatches", "best_windows", "window_costs"]


def window_costs(d: np.ndarray, row_of: np.ndarray, length: int) -> np.ndarray:
    """``cost[t, j] = sum_k d[t + k, j + k]`` for windows inside one map row (inf elsewhere).

    Parameters
    ----------
    d : (T, M) float
        Differences between T observations (one query row) and M map trees.
    row_of : (M,) int
        Map row of each column.
    length : int
        Window length N (>= 1).

    Returns
    -------
    (T - N + 1, M) float64
    """
    n_t, m = d.shape
    length = int(length)
    if length < 1:
        raise ValueError("length must be >= 1")
    if n_t < length:
        return np.full((0, m), np.inf)
    p = np.zeros((n_t + 1, m + 1))
    for t in range(n_t):
        p[t + 1, 1:] = p[t, :-1] + d[t]
    cost = np.full((n_t - length + 1, m), np.inf)
    if m >= length:
        valid = row_of[: m - length + 1] == row_of[length - 1 :]
        c = p[length:, length:] - p[: n_t - length + 1, : m - length + 1]
        cost[:, : m - length + 1] = np.where(valid[None, :], c, np.inf)
    return cost


@dataclass(frozen=True)
class WindowMatches:
    """Best map window of every query window of one length (one query row).

    Attributes
    ----------
    length : int
    window_start : (W,) int64
        First observation of each window (relative to the ``d`` given).
    map_start : (W,) int64
        Map tree matched to the window's first observation; -1 where no map window fits.
    step : int
        +1 (observation ``t + k`` -> tree ``map_start + k``) or -1 (mirrored: ``map_start - k``).
    cost : (W,) float64
        Cost of the best match.
    runner_up : (W,) float64
        Cheapest match at least ``length`` trees away from the best (inf if none).
    """

    length: int
    window_start: np.ndarray
    map_start: np.ndarray
    step: int
    cost: np.ndarray
    runner_up: np.ndarray

    def trees(self) -> np.ndarray:
        """(W, N) matched map tree of each window's observations."""
        k = np.arange(self.length)
        return self.map_start[:, None] + self.step * k[None, :]

    def confident(self, margin: float) -> np.ndarray:
        """(W,) bool: matched, and the runner-up costs at least ``margin`` times the best."""
        return (self.map_start >= 0) & (self.runner_up >= margin * self.cost)


def best_windows(
    d: np.ndarray, row_of: np.ndarray, length: int, mirrored: bool = False
) -> WindowMatches:
    """Exhaustive sequence matching of one query row (module docstring).

    Parameters
    ----------
    d : (T, M) float
        Differences of the row's observations to the map trees; for ``mirrored``, computed
        against the *mirrored* map signatures.
    row_of : (M,) int
        Map row of each map tree (rows contiguous).
    length : int
    mirrored : bool
        Match in mirrored order (reverse gear).
    """
    m = d.shape[1]
    if mirrored:
        # flip the map: a window at flipped column c covers trees M-1-c, M-2-c, ...
        cost = window_costs(d[:, ::-1], np.asarray(row_of)[::-1], length)
    else:
        cost = window_costs(d, np.asarray(row_of), length)
    n_w = cost.shape[0]
    if n_w == 0 or m == 0:
        empty = np.zeros(0)
        return WindowMatches(
            int(length),
            np.zeros(0, np.int64),
            np.zeros(0, np.int64),
            -1 if mirrored else 1,
            empty,
            empty,
        )
    col = np.argmin(cost, axis=1)
    best = cost[np.arange(n_w), col]
    far = np.abs(np.arange(m)[None, :] - col[:, None]) >= length
    runner = np.where(far, cost, np.inf).min(axis=1)
    ok = np.isfinite(best)
    start = np.where(ok, (m - 1 - col) if mirrored else col, -1).astype(np.int64)
    return WindowMatches(
        int(length), np.arange(n_w, dtype=np.int64), start, -1 if mirrored else 1, best, runner
    )

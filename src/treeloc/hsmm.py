"""Explicit-duration hidden semi-Markov model (HSMM): segment-level Viterbi in log space.

A plain kernel, independent of the orchard model of :mod:`treeloc.segment` (paper 3.1; the
algorithm is the segment-level Viterbi of Yu 2010 [15], in the log domain of Rabiner [16]).

Model
-----
A state sequence of length ``T`` is a concatenation of segments ``(state_k, d_k)``,
``k = 1..K``, with ``sum_k d_k = T``. Its log score is::

    log_start[state_1]
    + sum_{k=2..K} log_trans[state_{k-1}, state_k]
    + sum_{k=1..K} w_k(state_k, d_k)
    + sum_{t=0..T-1} log_obs[t, state(t)]

where, for an interior segment, ``w_k(s, d) = log_dur[s, d-1]`` (``log P(D_s = d)``).

End censoring (``censor_ends=True``): the first and the last segment of the sequence may be cut
short by the start and the end of the data, so only a lower bound on their true duration is
known. For them the duration term is the log survival function
``w(s, d) = log S_s(d) = log sum_{e >= d} exp(log_dur[s, e-1])`` (``log P(D_s >= d)`` when
``log_dur`` rows are normalised) instead of ``log P(D_s = d)``. A single segment covering the
whole sequence is both first and last and gets the survival term once. ``log_start`` is still
the distribution of the first state. Without censoring every segment, the first and the last
included, uses ``log P(D = d)``.

Durations are bounded by ``Dmax`` (the width of ``log_dur``); entries of ``-inf`` are impossible
durations, and the kernel skips durations past each state's last finite entry, so a state with
a short support costs only its support. Self-transitions are not part of the usual HSMM
(pass ``-inf`` on the diagonal of ``log_trans``), but a finite diagonal is honoured: it lets a
segment be followed by another of the same state.

Point events (ours, optional, :class:`Events`): positions along the sequence (in steps, a
point at ``x`` lies in step ``floor(x)``), such as the trunks of a row of trees. A segment of a
state that the events concern, ``[u, t)`` holding ``n`` of them, adds to its score
``log_none`` if ``n = 0``; ``max(-0.5 * ((x - (u + t) / 2) / centre_std) ** 2, centre_floor)``
if ``n = 1`` (the event near the segment's middle); ``(n - 1) * log_extra`` if ``n >= 2``. An
end-censored segment (cut short, its middle unknown) gets only the ``n >= 2`` term. Without
events the model is the plain HSMM above.

Cost: ``O(T * S * Dmax + T * S^2)`` time, ``O(T * S)`` memory, thanks to cumulative sums of
``log_obs`` that make each (end time, state, duration) candidate O(1). Entries of ``-inf`` in
``log_obs`` (a state impossible at a step) are exact: the sums run over the finite entries
only, and a separate running count of ``-inf`` entries excludes every segment that holds one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

__all__ = ["Events", "hsmm_viterbi", "log_survival", "path_log_score", "segments_from_states"]

_NEG_INF = -np.inf


@dataclass(frozen=True)
class Events:
    """Point events and the segment term they add (module docstring).

    Attributes
    ----------
    position : (E,) float64
        Event positions in steps (a point at ``x`` lies in step ``floor(x)``), any order.
    states : tuple of int
        The states whose segments the term concerns.
    log_none : float or tuple of float
        Log weight of such a segment holding no event (<= 0); a tuple gives one per state of
        ``states``.
    log_extra : float
        Log weight of each event past the first in one segment (<= 0).
    centre_std : float
        Standard deviation (steps) of a single event's offset from the segment's middle.
    centre_floor : float
        Lowest log weight of that offset (an event far off the middle costs at most this).
    """

    position: np.ndarray
    states: tuple[int, ...]
    log_none: float | tuple[float, ...] = 0.0
    log_extra: float = 0.0
    centre_std: float = np.inf
    centre_floor: float = -np.inf

    def arrays(self, n_t: int, n_s: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Kernel inputs: sorted positions, ``cum[t]`` (events in steps < t), state mask,
        per-state parameters ``[log_none, log_extra, centre_std, centre_floor]`` (S, 4)."""
        pos = np.sort(np.asarray(self.position, dtype=np.float64).ravel())
        if not np.isfinite(pos).all():
            raise ValueError("event positions must be finite")
        step = np.floor(pos).astype(np.int64)
        cum = np.searchsorted(step, np.arange(n_t + 1), side="left").astype(np.int64)
        none = np.broadcast_to(np.asarray(self.log_none, dtype=np.float64), (len(self.states),))
        mask = np.zeros(n_s, dtype=np.bool_)
        par = np.zeros((n_s, 4))
        par[:, 2] = 1.0
        for s, log_none in zip(self.states, none, strict=True):
            if not 0 <= s < n_s:
                raise ValueError(f"event state {s} out of range for {n_s} states")
            mask[s] = True
            par[s] = (log_none, self.log_extra, self.centre_std, self.centre_floor)
        if np.isnan(par).any() or (par[:, :2] > 0).any() or not (par[:, 2] > 0).all():
            raise ValueError("events need log_none, log_extra <= 0 and centre_std > 0")
        return pos, cum, mask, par


def _no_events(n_t: int, n_s: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    return (
        np.zeros(0),
        np.zeros(n_t + 1, dtype=np.int64),
        np.zeros(n_s, dtype=np.bool_),
        np.tile(np.array([0.0, 0.0, 1.0, 0.0]), (n_s, 1)),
    )


@numba.njit(cache=True)
def _event_term(u, t, censored, ev_pos, ev_cum, par):
    n = ev_cum[t] - ev_cum[u]
    if n >= 2:
        return (n - 1) * par[1]
    if censored:
        return 0.0
    if n == 0:
        return par[0]
    z = (ev_pos[ev_cum[u]] - 0.5 * (u + t)) / par[2]
    return max(-0.5 * z * z, par[3])


@numba.njit(cache=True)
def _log_survival(log_dur: np.ndarray) -> np.ndarray:
    n_states, d_max = log_dur.shape
    out = np.full((n_states, d_max), -np.inf)
    for s in range(n_states):
        acc = -np.inf
        for e in range(d_max - 1, -1, -1):
            v = log_dur[s, e]
            if v > acc:
                acc = v + np.log1p(np.exp(acc - v))
            elif acc > -np.inf:
                acc = acc + np.log1p(np.exp(v - acc))
            out[s, e] = acc
    return out


def log_survival(log_dur: np.ndarray) -> np.ndarray:
    """Log survival function of the duration distributions.

    Parameters
    ----------
    log_dur : (S, Dmax) float64
        ``log_dur[s, d-1]`` is the log probability that a segment of state ``s`` lasts ``d``.

    Returns
    -------
    (S, Dmax) float64
        ``out[s, d-1] = log sum_{e >= d} exp(log_dur[s, e-1])``, i.e. ``log P(D_s >= d)``.
    """
    return _log_survival(np.ascontiguousarray(log_dur, dtype=np.float64))


@numba.njit(cache=True, nogil=True)
def _viterbi_kernel(
    log_obs, log_trans, log_dur, log_start, censor_ends, ev_pos, ev_cum, ev_mask, ev_par
):
    n_t, n_s = log_obs.shape
    d_max = log_dur.shape[1]
    log_surv = _log_survival(log_dur)

    # Per-state support: the last duration with a finite weight.
    d_top = np.zeros(n_s, dtype=np.int64)
    for s in range(n_s):
        for e in range(d_max):
            if log_dur[s, e] > -np.inf:
                d_top[s] = e + 1

    # cum[t, s] = sum of the finite log_obs[u, s], u < t; n_inf[t, s] = how many were -inf.
    # A segment [u, t) scores -inf exactly when it holds a -inf entry (n_inf differs), and
    # cum[t] - cum[u] otherwise: a running sum through -inf would give -inf - -inf = NaN.
    cum = np.zeros((n_t + 1, n_s))
    n_inf = np.zeros((n_t + 1, n_s), dtype=np.int64)
    for t in range(n_t):
        for s in range(n_s):
            v = log_obs[t, s]
            if v == -np.inf:
                cum[t + 1, s] = cum[t, s]
                n_inf[t + 1, s] = n_inf[t, s] + 1
            else:
                cum[t + 1, s] = cum[t, s] + v
                n_inf[t + 1, s] = n_inf[t, s]

    # delta[t, s]: best score of [0, t) whose last segment (state s) ends at t and is followed
    # by another segment (so it is not censored at the end).
    delta = np.full((n_t + 1, n_s), -np.inf)
    best_d = np.zeros((n_t + 1, n_s), dtype=np.int64)
    # enter[u, s]: best score of [0, u) followed by a transition into s at u.
    enter = np.full((n_t + 1, n_s), -np.inf)
    enter_from = np.full((n_t + 1, n_s), -1, dtype=np.int64)

    for t in range(1, n_t + 1):
        for s in range(n_s):
            best = -np.inf
            arg = 0
            top = min(t, d_top[s])
            for d in range(1, top + 1):
                u = t - d
                if n_inf[t, s] != n_inf[u, s]:
                    break  # [u, t) holds a -inf entry, and so does every longer segment
                if u == 0:
                    dur = log_surv[s, d - 1] if censor_ends else log_dur[s, d - 1]
                    prev = log_start[s]
                else:
                    dur = log_dur[s, d - 1]
                    prev = enter[u, s]
                v = prev + dur + (cum[t, s] - cum[u, s])
                if ev_mask[s]:
                    v += _event_term(u, t, censor_ends and u == 0, ev_pos, ev_cum, ev_par[s])
                if v > best:
                    best = v
                    arg = d
            delta[t, s] = best
            best_d[t, s] = arg
        if t < n_t:
            for s in range(n_s):
                best = -np.inf
                arg = -1
                for r in range(n_s):
                    v = delta[t, r] + log_trans[r, s]
                    if v > best:
                        best = v
                        arg = r
                enter[t, s] = best
                enter_from[t, s] = arg

    # The last segment: censored ends use the survival function.
    final = np.full(n_s, -np.inf)
    final_d = np.zeros(n_s, dtype=np.int64)
    for s in range(n_s):
        if not censor_ends:
            final[s] = delta[n_t, s]
            final_d[s] = best_d[n_t, s]
            continue
        best = -np.inf
        arg = 0
        top = min(n_t, d_top[s])
        for d in range(1, top + 1):
            u = n_t - d
            if n_inf[n_t, s] != n_inf[u, s]:
                break
            prev = log_start[s] if u == 0 else enter[u, s]
            v = prev + log_surv[s, d - 1] + (cum[n_t, s] - cum[u, s])
            if ev_mask[s]:
                v += _event_term(u, n_t, True, ev_pos, ev_cum, ev_par[s])
            if v > best:
                best = v
                arg = d
        final[s] = best
        final_d[s] = arg

    s_best = 0
    score = -np.inf
    for s in range(n_s):
        if final[s] > score:
            score = final[s]
            s_best = s

    states = np.full(n_t, -1, dtype=np.int64)
    if score == -np.inf:
        return states, score
    t = n_t
    s = s_best
    d = final_d[s]
    while True:
        for u in range(t - d, t):
            states[u] = s
        t -= d
        if t == 0:
            break
        s = enter_from[t, s]
        d = best_d[t, s]
    return states, score


def _as_inputs(log_obs, log_trans, log_dur, log_start):
    log_obs = np.ascontiguousarray(log_obs, dtype=np.float64)
    log_trans = np.ascontiguousarray(log_trans, dtype=np.float64)
    log_dur = np.ascontiguousarray(log_dur, dtype=np.float64)
    log_start = np.ascontiguousarray(log_start, dtype=np.float64)
    if log_obs.ndim != 2:
        raise ValueError(f"log_obs must be (T, S), got shape {log_obs.shape}")
    n_s = log_obs.shape[1]
    if log_trans.shape != (n_s, n_s):
        raise ValueError(f"log_trans must be ({n_s}, {n_s}), got {log_trans.shape}")
    if log_dur.ndim != 2 or log_dur.shape[0] != n_s or log_dur.shape[1] < 1:
        raise ValueError(f"log_dur must be ({n_s}, Dmax >= 1), got {log_dur.shape}")
    if log_start.shape != (n_s,):
        raise ValueError(f"log_start must be ({n_s},), got {log_start.shape}")
    for name, a in (
        ("log_obs", log_obs),
        ("log_trans", log_trans),
        ("log_dur", log_dur),
        ("log_start", log_start),
    ):
        if np.isnan(a).any() or np.isposinf(a).any():
            raise ValueError(f"{name} contains NaN or +inf")
    return log_obs, log_trans, log_dur, log_start


def hsmm_viterbi(
    log_obs: np.ndarray,
    log_trans: np.ndarray,
    log_dur: np.ndarray,
    log_start: np.ndarray,
    censor_ends: bool,
    events: Events | None = None,
) -> tuple[np.ndarray, float]:
    """Most probable state sequence of an explicit-duration HSMM (segment-level Viterbi).

    Parameters
    ----------
    log_obs : (T, S) float64
        ``log p(x_t | state s)`` per time step (slice) and state.
    log_trans : (S, S) float64
        Log transition probabilities between segments, ``log_trans[from, to]``; the diagonal
        is normally ``-inf`` (see the module docstring).
    log_dur : (S, Dmax) float64
        ``log_dur[s, d]`` is ``log P(duration = d + 1)`` for state ``s``; ``-inf`` where
        impossible.
    log_start : (S,) float64
        Log probability of the first segment's state.
    censor_ends : bool
        If true, the first and the last segment may be cut short by the ends of the sequence
        and are weighted by the survival function ``log P(D >= d)`` (module docstring).
    events : Events, optional
        Point events and their segment term (module docstring); none by default.

    Returns
    -------
    states : (T,) int64
        The decoded state per time step.
    log_score : float
        The joint log score of that path (module docstring); ``-inf`` never happens: a
        sequence without any feasible segmentation raises.

    Raises
    ------
    ValueError
        On malformed inputs, or when no segmentation has a finite score.
    """
    log_obs, log_trans, log_dur, log_start = _as_inputs(log_obs, log_trans, log_dur, log_start)
    if log_obs.shape[0] == 0:
        return np.zeros(0, dtype=np.int64), 0.0
    n_t, n_s = log_obs.shape
    ev = events.arrays(n_t, n_s) if events is not None else _no_events(n_t, n_s)
    states, score = _viterbi_kernel(log_obs, log_trans, log_dur, log_start, bool(censor_ends), *ev)
    if not np.isfinite(score):
        raise ValueError(
            "no segmentation of the sequence has a finite score "
            "(durations, transitions or observations exclude every path)"
        )
    return states, float(score)


def segments_from_states(states: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run-length segments of a state sequence.

    Parameters
    ----------
    states : (T,) int

    Returns
    -------
    start : (K,) int64
        First index of each segment.
    end : (K,) int64
        One past the last index (exclusive).
    state : (K,) int64
        State of each segment.

    Notes
    -----
    Runs of equal states are merged, so a path that used a self-transition comes back as one
    segment.
    """
    states = np.asarray(states)
    if states.ndim != 1:
        raise ValueError(f"states must be 1-D, got shape {states.shape}")
    n = states.shape[0]
    if n == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty.copy(), empty.copy()
    change = np.flatnonzero(states[1:] != states[:-1]) + 1
    start = np.concatenate(([0], change)).astype(np.int64)
    end = np.concatenate((change, [n])).astype(np.int64)
    return start, end, states[start].astype(np.int64)


def path_log_score(
    segments: list[tuple[int, int]],
    log_obs: np.ndarray,
    log_trans: np.ndarray,
    log_dur: np.ndarray,
    log_start: np.ndarray,
    censor_ends: bool,
    events: Events | None = None,
) -> float:
    """Log score of one explicit segmentation, by the formula of the module docstring.

    Parameters
    ----------
    segments : list of (state, duration)
        The segments in order; durations must sum to ``T``.
    log_obs, log_trans, log_dur, log_start, censor_ends, events
        As in :func:`hsmm_viterbi`.

    Returns
    -------
    float
        The joint log score (``-inf`` for an impossible segmentation).
    """
    log_obs, log_trans, log_dur, log_start = _as_inputs(log_obs, log_trans, log_dur, log_start)
    d_max = log_dur.shape[1]
    if sum(d for _, d in segments) != log_obs.shape[0]:
        raise ValueError("segment durations do not sum to T")
    log_surv = log_survival(log_dur)
    n_t, n_s = log_obs.shape
    ev_pos, ev_cum, ev_mask, ev_par = (
        events.arrays(n_t, n_s) if events is not None else _no_events(n_t, n_s)
    )
    score = 0.0
    t = 0
    n_seg = len(segments)
    for k, (s, d) in enumerate(segments):
        if d < 1 or d > d_max:
            return -np.inf
        if k == 0:
            score += log_start[s]
        else:
            score += log_trans[segments[k - 1][0], s]
        censored = censor_ends and (k == 0 or k == n_seg - 1)
        score += log_surv[s, d - 1] if censored else log_dur[s, d - 1]
        score += log_obs[t : t + d, s].sum()
        if ev_mask[s]:
            score += _event_term(t, t + d, censored, ev_pos, ev_cum, ev_par[s])
        t += d
    return float(score)

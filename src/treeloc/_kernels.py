"""Private numba kernels shared by several stages (Eq. 2, the likelihood lookup, reductions).

Parallel kernels come in two compiled variants, serial and parallel (:func:`sized_kernel`):
the caller picks one by the size of its input, so small calls never pay for waking threads and
no library call changes numba's thread count. The process's thread count is set once, at the
command-line edge (``NUMBA_NUM_THREADS`` or ``numba.set_num_threads``).
"""

from __future__ import annotations

import types
from collections.abc import Callable
from typing import Any

import numba
import numpy as np

#: fastmath flags of the Eq. 2 kernels: reassociation lets LLVM vectorise the L1 sums; no
#: ``nnan`` / ``ninf`` (the kernels compare against inf)
FASTMATH = {"reassoc", "nsz", "arcp", "contract"}

#: below this many items per call the serial variant runs: starting threads (and, on a loaded
#: machine, waiting for a busy core) costs more than the work
PARALLEL_MIN_ITEMS = 200_000


class SizedKernel:
    """A numba kernel compiled twice: ``serial`` (prange as range) and ``parallel``.

    ``kernel.sized(n)(*args)`` runs the variant suited to ``n`` items of work;
    ``kernel(*args)`` runs the parallel one.
    """

    def __init__(self, fn: Callable[..., Any], **options: Any) -> None:
        self.parallel = numba.njit(cache=True, parallel=True, **options)(fn)
        # a distinct function object and name, so numba's on-disk cache keeps both variants
        clone = types.FunctionType(
            fn.__code__, fn.__globals__, fn.__name__ + "_serial", fn.__defaults__, fn.__closure__
        )
        clone.__qualname__ = fn.__qualname__ + "_serial"
        clone.__module__ = fn.__module__
        clone.__doc__ = fn.__doc__
        self.serial = numba.njit(cache=True, **options)(clone)
        self.__doc__ = fn.__doc__
        self.__name__ = fn.__name__

    def sized(self, n_items: int, threshold: int = PARALLEL_MIN_ITEMS) -> Callable[..., Any]:
        """The variant for ``n_items`` of work: serial below ``threshold``."""
        return self.parallel if n_items >= threshold else self.serial

    def __call__(self, *args: Any) -> Any:
        return self.parallel(*args)


def sized_kernel(**options: Any) -> Callable[[Callable[..., Any]], SizedKernel]:
    """Decorator: compile ``fn`` as a :class:`SizedKernel` (numba options as for ``njit``)."""

    def wrap(fn: Callable[..., Any]) -> SizedKernel:
        return SizedKernel(fn, **options)

    return wrap


@numba.njit(cache=True, inline="always", fastmath=FASTMATH)
def aligned_l1(a, b):  # type: ignore[no-untyped-def]
    """Eq. 2 on two 1-D arrays (any order of lengths): min over alignments of the L1 norm."""
    if a.size >= b.size:
        long_ = a
        short = b
    else:
        long_ = b
        short = a
    nl = long_.size
    ns = short.size
    total = 0.0
    for k in range(nl):
        total += abs(long_[k])
    best = np.inf
    for i in range(nl - ns + 1):
        # |long - pad(short)|_1 = sum|long| + sum over the overlap of (|long - short| - |long|)
        acc = 0.0
        for k in range(ns):
            x = long_[i + k]
            acc += abs(x - short[k]) - abs(x)
        if acc < best:
            best = acc
    return total + best


@numba.njit(cache=True, inline="always")
def lookup_one(v, xp, fp, floor, bucket, x0, inv_h):  # type: ignore[no-untyped-def]
    """Piecewise-linear L(v) over knots ``xp``/values ``fp``, floored, O(1) by bucket index."""
    m = xp.size
    if v <= xp[0]:
        return fp[0]
    if v >= xp[m - 1]:
        return floor
    g = int((v - x0) * inv_h)
    if g >= bucket.size:
        g = bucket.size - 1
    j = bucket[g]
    while j < m - 2 and xp[j + 1] <= v:
        j += 1
    dx = xp[j + 1] - xp[j]
    y = fp[j] + (fp[j + 1] - fp[j]) * (v - xp[j]) / dx if dx > 0 else fp[j + 1]
    return y if y > floor else floor


@numba.njit(cache=True)
def segment_reduce(values, offsets, use_max):  # type: ignore[no-untyped-def]
    """Per ragged segment: max (``use_max``) or sum of its values; 0 for an empty segment."""
    n = offsets.size - 1
    out = np.zeros(n, dtype=np.float64)
    for j in range(n):
        a = offsets[j]
        b = offsets[j + 1]
        if b > a:
            acc = values[a]
            for k in range(a + 1, b):
                if use_max:
                    if values[k] > acc:
                        acc = values[k]
                else:
                    acc += values[k]
            out[j] = acc
    return out

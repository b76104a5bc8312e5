"""Tree characterisation: height / volume signatures and their aligned L1 difference (paper 3.2).

A tree's *signature* is the vector of its per-slice values (slice max height above ground for
the height signature, occupied-voxel volume for the volume signature), in scanning order.
Signatures of a set of trees are stored ragged (:class:`Signatures`): one flat ``values``
array and ``offsets`` into it, so that a map of 10^6 trees is two arrays.

The difference of two signatures is Eq. 2 of the paper: with ``N_long >= N_short``, the
shorter one is zero-padded at each of the ``N = N_long - N_short + 1`` alignments (Eq. 1) and
the minimum L1 norm over the alignments is taken.

The scalar comparison descriptors of Table 2 (max height alone, total volume alone) are
reductions of a signature compared by absolute difference; see :class:`Descriptor`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum

import numba
import numpy as np

from treeloc._kernels import FASTMATH, aligned_l1, segment_reduce, sized_kernel

__all__ = [
    "Descriptor",
    "Signatures",
    "descriptor_difference_one_vs_many",
    "scalar_descriptor",
    "signature_difference",
    "signature_difference_many_vs_many",
    "signature_difference_one_vs_many",
    "signature_difference_subset",
]


@dataclass(frozen=True)
class Signatures:
    """Ragged set of N float64 signatures.

    Parameters
    ----------
    values : (K,) float64
        All signatures concatenated, K = sum of lengths.
    offsets : (N+1,) int64
        Signature ``i`` is ``values[offsets[i]:offsets[i+1]]``; ``offsets[0] == 0``,
        ``offsets[-1] == K``, non-decreasing.
    """

    values: np.ndarray
    offsets: np.ndarray

    def __post_init__(self) -> None:
        values = np.ascontiguousarray(self.values, dtype=np.float64)
        offsets = np.ascontiguousarray(self.offsets, dtype=np.int64)
        if values.ndim != 1 or offsets.ndim != 1 or offsets.size < 1:
            raise ValueError("values must be (K,) and offsets (N+1,) with N >= 0")
        if offsets[0] != 0 or offsets[-1] != values.size or np.any(np.diff(offsets) < 0):
            raise ValueError("offsets must start at 0, end at len(values) and never decrease")
        values.flags.writeable = False
        offsets.flags.writeable = False
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "offsets", offsets)

    @classmethod
    def from_list(cls, signatures: Sequence[np.ndarray]) -> Signatures:
        """Build from a list of 1-D arrays (one per tree, each (L_i,))."""
        arrays = [np.asarray(s, dtype=np.float64).ravel() for s in signatures]
        offsets = np.zeros(len(arrays) + 1, dtype=np.int64)
        if arrays:
            offsets[1:] = np.cumsum([a.size for a in arrays])
            values = np.concatenate(arrays) if offsets[-1] else np.zeros(0)
        else:
            values = np.zeros(0)
        return cls(values, offsets)

    @classmethod
    def concatenate(cls, parts: Sequence[Signatures]) -> Signatures:
        """Concatenate several sets, in order."""
        if not parts:
            return cls(np.zeros(0), np.zeros(1, dtype=np.int64))
        values = np.concatenate([p.values for p in parts])
        shifts = np.cumsum([0] + [p.values.size for p in parts[:-1]])
        offsets = np.concatenate(
            [np.zeros(1, dtype=np.int64)]
            + [p.offsets[1:] + s for p, s in zip(parts, shifts, strict=True)]
        )
        return cls(values, offsets)

    def __len__(self) -> int:
        return int(self.offsets.size - 1)

    def __getitem__(self, i: int) -> np.ndarray:
        """Signature ``i`` as a read-only (L_i,) view."""
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"signature index {i} out of range for {n} signatures")
        i = i % n
        return self.values[self.offsets[i] : self.offsets[i + 1]]

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    @property
    def lengths(self) -> np.ndarray:
        """(N,) int64 number of slices of each signature."""
        return np.diff(self.offsets)

    def to_list(self) -> list[np.ndarray]:
        """List of N copies, each (L_i,)."""
        return [np.array(s) for s in self]

    def mirrored(self) -> Signatures:
        """Every signature reversed (the tree seen while driving the other way); same order of
        trees."""
        return Signatures(_mirror(self.values, self.offsets), self.offsets)

    def take(self, indices: np.ndarray | Sequence[int]) -> Signatures:
        """Signatures ``indices`` (M,) in that order (repeats allowed)."""
        idx = np.asarray(indices, dtype=np.int64).ravel()
        n = len(self)
        if idx.size and (idx.min() < -n or idx.max() >= n):
            raise IndexError("take: index out of range")
        idx = idx % max(n, 1)
        lengths = self.lengths[idx]
        offsets = np.zeros(idx.size + 1, dtype=np.int64)
        np.cumsum(lengths, out=offsets[1:])
        values = _gather(self.values, self.offsets, idx, offsets)
        return Signatures(values, offsets)


@numba.njit(cache=True)
def _mirror(values, offsets):
    out = np.empty_like(values)
    for i in range(offsets.size - 1):
        a = offsets[i]
        b = offsets[i + 1]
        for k in range(b - a):
            out[a + k] = values[b - 1 - k]
    return out


@numba.njit(cache=True)
def _gather(values, offsets, idx, new_offsets):
    out = np.empty(new_offsets[-1], dtype=np.float64)
    for j in range(idx.size):
        a = offsets[idx[j]]
        n = new_offsets[j + 1] - new_offsets[j]
        o = new_offsets[j]
        for k in range(n):
            out[o + k] = values[a + k]
    return out


@numba.njit(cache=True, fastmath=FASTMATH)
def _signature_difference(a, b):
    return aligned_l1(a, b)


@sized_kernel(fastmath=FASTMATH)
def _one_vs_many(obs, values, offsets):
    n = offsets.size - 1
    out = np.empty(n, dtype=np.float64)
    for j in numba.prange(n):
        out[j] = aligned_l1(obs, values[offsets[j] : offsets[j + 1]])
    return out


@sized_kernel(fastmath=FASTMATH)
def _many_vs_many(va, oa, vb, ob):
    na = oa.size - 1
    nb = ob.size - 1
    out = np.empty((na, nb), dtype=np.float64)
    for i in numba.prange(na):
        a = va[oa[i] : oa[i + 1]]
        for j in range(nb):
            out[i, j] = aligned_l1(a, vb[ob[j] : ob[j + 1]])
    return out


def signature_difference(a: np.ndarray, b: np.ndarray) -> float:
    """Signature difference of Eq. 2 (paper 3.2).

    Parameters
    ----------
    a, b : (La,), (Lb,) float
        Two signatures; either may be the longer one (the difference is symmetric).

    Returns
    -------
    float
        ``min_i | s_long - [0(i), s_short, 0(N - i - 1)] |_1`` over the
        ``N = N_long - N_short + 1`` alignments (Eq. 1-2). Two empty signatures give 0.
    """
    return float(
        _signature_difference(
            np.ascontiguousarray(a, dtype=np.float64), np.ascontiguousarray(b, dtype=np.float64)
        )
    )


def signature_difference_one_vs_many(obs: np.ndarray, sigs: Signatures) -> np.ndarray:
    """Eq. 2 between one observed signature and every signature of a set (parallel kernel).

    Parameters
    ----------
    obs : (L,) float
        The observed signature.
    sigs : Signatures
        N map signatures.

    Returns
    -------
    (N,) float64
        ``out[j] = signature_difference(obs, sigs[j])``.
    """
    obs = np.ascontiguousarray(obs, dtype=np.float64)
    return _one_vs_many.sized(len(sigs))(obs, sigs.values, sigs.offsets)


def signature_difference_many_vs_many(a: Signatures, b: Signatures) -> np.ndarray:
    """Eq. 2 between every pair: (Na, Nb) float64 with ``out[i, j] = d(a[i], b[j])``."""
    return _many_vs_many.sized(len(a) * len(b))(a.values, a.offsets, b.values, b.offsets)


class Descriptor(StrEnum):
    """Tree descriptors compared in Table 2 of the paper.

    The signature descriptors are compared with Eq. 2; the scalar ones are reductions of a
    signature (max of the height signature, sum of the volume signature) compared by absolute
    difference.
    """

    HEIGHT_SIGNATURE = "height_signature"
    VOLUME_SIGNATURE = "volume_signature"
    MAX_HEIGHT = "max_height"
    TOTAL_VOLUME = "total_volume"

    @property
    def is_scalar(self) -> bool:
        """True for the scalar descriptors (MAX_HEIGHT, TOTAL_VOLUME)."""
        return self in (Descriptor.MAX_HEIGHT, Descriptor.TOTAL_VOLUME)

    @property
    def uses_volume(self) -> bool:
        """True when the descriptor is built from the volume signature, else the height one."""
        return self in (Descriptor.VOLUME_SIGNATURE, Descriptor.TOTAL_VOLUME)


def scalar_descriptor(descriptor: Descriptor, sigs: Signatures) -> np.ndarray:
    """Scalar descriptor of every signature: (N,) float64.

    MAX_HEIGHT is the max of each (height) signature, TOTAL_VOLUME the sum of each (volume)
    signature; empty signatures give 0. For the signature descriptors this raises ValueError.
    """
    descriptor = Descriptor(descriptor)
    if descriptor is Descriptor.MAX_HEIGHT:
        return segment_reduce(sigs.values, sigs.offsets, True)
    if descriptor is Descriptor.TOTAL_VOLUME:
        return segment_reduce(sigs.values, sigs.offsets, False)
    raise ValueError(f"{descriptor.value} is not a scalar descriptor")


def descriptor_difference_one_vs_many(
    descriptor: Descriptor, obs: np.ndarray, sigs: Signatures
) -> np.ndarray:
    """Difference between one observation and every map tree under a Table 2 descriptor.

    Parameters
    ----------
    descriptor : Descriptor
        Which descriptor to compare.
    obs : (L,) float
        The observed signature of the matching kind (height signature for HEIGHT_SIGNATURE
        and MAX_HEIGHT, volume signature for VOLUME_SIGNATURE and TOTAL_VOLUME).
    sigs : Signatures
        N map signatures of the same kind.

    Returns
    -------
    (N,) float64
        Eq. 2 for the signature descriptors; ``|f(obs) - f(sigs[j])|`` for the scalar ones,
        f = max (MAX_HEIGHT) or sum (TOTAL_VOLUME).
    """
    descriptor = Descriptor(descriptor)
    if not descriptor.is_scalar:
        return signature_difference_one_vs_many(obs, sigs)
    one = Signatures.from_list([obs])
    return np.abs(scalar_descriptor(descriptor, sigs) - scalar_descriptor(descriptor, one)[0])


@sized_kernel(fastmath=FASTMATH)
def _one_vs_subset(obs, values, offsets, indices):
    out = np.empty(indices.size, dtype=np.float64)
    for m in numba.prange(indices.size):
        j = indices[m]
        out[m] = aligned_l1(obs, values[offsets[j] : offsets[j + 1]])
    return out


def signature_difference_subset(
    obs: np.ndarray, sigs: Signatures, indices: np.ndarray
) -> np.ndarray:
    """Eq. 2 between one observation and the signatures ``indices`` (M,) only: (M,) float64."""
    idx = np.ascontiguousarray(indices, dtype=np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= len(sigs)):
        raise IndexError("signature_difference_subset: index out of range")
    obs = np.ascontiguousarray(obs, dtype=np.float64)
    return _one_vs_subset.sized(idx.size)(obs, sigs.values, sigs.offsets, idx)

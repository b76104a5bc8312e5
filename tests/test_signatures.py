"""Signatures and the Eq. 2 difference, against a brute-force Python oracle."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from treeloc.signatures import (
    Descriptor,
    Signatures,
    descriptor_difference_one_vs_many,
    scalar_descriptor,
    signature_difference,
    signature_difference_many_vs_many,
    signature_difference_one_vs_many,
)


def eq2_oracle(a: list[float], b: list[float]) -> float:
    """Eq. 1-2 literally: pad the shorter with zeros at every alignment, min L1."""
    long_, short = (a, b) if len(a) >= len(b) else (b, a)
    n = len(long_) - len(short) + 1
    best = float("inf")
    for i in range(n):
        padded = [0.0] * i + list(short) + [0.0] * (n - i - 1)
        assert len(padded) == len(long_)
        best = min(best, sum(abs(x - y) for x, y in zip(long_, padded, strict=True)))
    return best


floats = st.floats(-10, 10, allow_nan=False, allow_infinity=False)
sig = st.lists(floats, min_size=0, max_size=12)


@settings(max_examples=300, deadline=None)
@given(sig, sig)
def test_signature_difference_matches_oracle(a, b):
    got = signature_difference(np.array(a), np.array(b))
    assert got == pytest.approx(eq2_oracle(a, b), abs=1e-9, rel=1e-12)
    # symmetric by construction
    assert got == pytest.approx(signature_difference(np.array(b), np.array(a)), abs=1e-12)


@settings(max_examples=60, deadline=None)
@given(sig, st.lists(sig, min_size=0, max_size=8))
def test_one_vs_many_matches_scalar(obs, many):
    sigs = Signatures.from_list([np.array(s) for s in many])
    got = signature_difference_one_vs_many(np.array(obs), sigs)
    assert got.shape == (len(many),)
    want = [signature_difference(np.array(obs), np.array(s)) for s in many]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_known_value():
    # long [1,2,3], short [2,3]: alignment 1 gives |1| + 0 + 0 = 1
    assert signature_difference(np.array([1.0, 2.0, 3.0]), np.array([2.0, 3.0])) == 1.0
    assert signature_difference(np.array([]), np.array([1.0, -2.0])) == 3.0
    assert signature_difference(np.array([]), np.array([])) == 0.0


def test_many_vs_many_and_random_realistic():
    rng = np.random.default_rng(7)
    a = Signatures.from_list([rng.uniform(3, 7, rng.integers(18, 33)) for _ in range(20)])
    b = Signatures.from_list([rng.uniform(3, 7, rng.integers(18, 33)) for _ in range(15)])
    m = signature_difference_many_vs_many(a, b)
    assert m.shape == (20, 15)
    for i in range(20):
        np.testing.assert_allclose(m[i], signature_difference_one_vs_many(a[i], b), atol=1e-12)
    i, j = 3, 4
    assert m[i, j] == pytest.approx(eq2_oracle(list(a[i]), list(b[j])), abs=1e-9)


def test_signatures_container():
    parts = [np.array([1.0, 2.0, 3.0]), np.array([]), np.array([4.0, 5.0])]
    s = Signatures.from_list(parts)
    assert len(s) == 3
    np.testing.assert_array_equal(s.lengths, [3, 0, 2])
    np.testing.assert_array_equal(s[2], [4.0, 5.0])
    np.testing.assert_array_equal(s[-1], [4.0, 5.0])
    m = s.mirrored()
    np.testing.assert_array_equal(m[0], [3.0, 2.0, 1.0])
    np.testing.assert_array_equal(m[2], [5.0, 4.0])
    t = s.take([2, 0, 2])
    assert [list(x) for x in t] == [[4.0, 5.0], [1.0, 2.0, 3.0], [4.0, 5.0]]
    c = Signatures.concatenate([s, t])
    assert len(c) == 6
    np.testing.assert_array_equal(c[4], [1.0, 2.0, 3.0])
    with pytest.raises(IndexError):
        s[3]
    with pytest.raises(ValueError):
        Signatures(np.zeros(3), np.array([0, 2]))
    # read-only
    with pytest.raises(ValueError):
        s.values[0] = 9.0
    empty = Signatures.from_list([])
    assert len(empty) == 0
    assert signature_difference_one_vs_many(np.ones(3), empty).shape == (0,)


def test_mirrored_difference_invariance():
    rng = np.random.default_rng(1)
    a = Signatures.from_list([rng.uniform(3, 7, rng.integers(5, 20)) for _ in range(10)])
    obs = rng.uniform(3, 7, 12)
    np.testing.assert_allclose(
        signature_difference_one_vs_many(obs[::-1].copy(), a.mirrored()),
        signature_difference_one_vs_many(obs, a),
        atol=1e-12,
    )


def test_scalar_descriptors():
    s = Signatures.from_list([np.array([1.0, 4.0, 2.0]), np.array([3.0]), np.array([])])
    np.testing.assert_array_equal(scalar_descriptor(Descriptor.MAX_HEIGHT, s), [4.0, 3.0, 0.0])
    np.testing.assert_array_equal(scalar_descriptor(Descriptor.TOTAL_VOLUME, s), [7.0, 3.0, 0.0])
    obs = np.array([2.0, 2.5])
    np.testing.assert_allclose(
        descriptor_difference_one_vs_many(Descriptor.MAX_HEIGHT, obs, s), [1.5, 0.5, 2.5]
    )
    np.testing.assert_allclose(
        descriptor_difference_one_vs_many(Descriptor.TOTAL_VOLUME, obs, s), [2.5, 1.5, 4.5]
    )
    np.testing.assert_allclose(
        descriptor_difference_one_vs_many(Descriptor.HEIGHT_SIGNATURE, obs, s),
        signature_difference_one_vs_many(obs, s),
    )
    with pytest.raises(ValueError):
        scalar_descriptor(Descriptor.VOLUME_SIGNATURE, s)


def test_subset_and_serial_parallel_variants_agree():
    import numba

    from treeloc._kernels import aligned_l1
    from treeloc.signatures import _one_vs_many, signature_difference_subset

    rng = np.random.default_rng(3)
    s = Signatures.from_list([rng.uniform(3, 7, rng.integers(18, 33)) for _ in range(50)])
    obs = rng.uniform(3, 7, 25)
    idx = np.array([4, 0, 49, 4])
    np.testing.assert_allclose(
        signature_difference_subset(obs, s, idx), signature_difference_one_vs_many(obs, s)[idx]
    )
    with pytest.raises(IndexError):
        signature_difference_subset(obs, s, np.array([50]))
    # both compiled variants give the same numbers; choosing one never changes the thread count
    before = numba.get_num_threads()
    serial = _one_vs_many.sized(10, threshold=100)(obs, s.values, s.offsets)
    parallel = _one_vs_many.sized(1000, threshold=100)(obs, s.values, s.offsets)
    assert _one_vs_many.sized(10, threshold=100) is _one_vs_many.serial
    np.testing.assert_allclose(serial, parallel, rtol=1e-12)  # fastmath may reassociate sums
    np.testing.assert_allclose(serial[7], aligned_l1(obs, s[7]))
    assert numba.get_num_threads() == before

"""Numba kernel of the trajectory reader's fast path (:func:`treeloc.io.trajectory._fast_table`).

Parses a plain table of decimal numbers (one byte delimiter, ``\\n`` line ends) straight from
its bytes, correctly rounded: the numbers ``float()`` (and ``np.loadtxt``) give. Imported
lazily, so that importing :mod:`treeloc.io.trajectory` needs no numba.

Rounding: a number with at most 18 significant digits and a decimal exponent ``-22 <= e <= 22``
is ``m * 10**e`` with an integer ``m``. Where ``m < 2**53`` both factors are exact doubles and one
IEEE multiplication or division rounds the exact value correctly (Clinger's fast path).
Otherwise ``m / 10**-e`` is computed in double-double arithmetic (error below ``2**-95`` of the
value) and its rounding to a double is accepted only if the exact value cannot lie on the other
side of a rounding midpoint; every number this does not settle (more digits, far exponents, a
value next to a midpoint) is flagged for ``float()`` on its own text.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

#: statuses of :func:`parse_table`
OK, UNSUPPORTED = 0, 1

_POW10 = np.array([10.0**k for k in range(23)])  # exact doubles: 10**k < 2**53 * 2**k

_SPLIT = 134217729.0  # 2**27 + 1 (Dekker's splitter)


@nb.njit(cache=True, inline="always")
def _two_prod(a: float, b: float) -> tuple[float, float]:
    """``p, e`` with ``p = fl(a * b)`` and ``p + e = a * b`` exactly (Dekker, without FMA)."""
    p = a * b
    c = _SPLIT * a
    ah = c - (c - a)
    al = a - ah
    c = _SPLIT * b
    bh = c - (c - b)
    bl = b - bh
    e = ((ah * bh - p) + ah * bl + al * bh) + al * bl
    return p, e


@nb.njit(cache=True)
def _divide(m: int, k: int, pow10: np.ndarray) -> tuple[float, bool]:
    """``m / 10**k`` correctly rounded, and whether that is proven (``0 < m < 10**18``)."""
    hi = float(m)
    lo = float(m - np.int64(hi))  # exact: |m - hi| <= 2**10 for m < 2**63
    d = pow10[k]
    q1 = hi / d
    p, pe = _two_prod(q1, d)
    r = ((hi - p) - pe) + lo  # hi - p is exact (Sterbenz): p is within an ulp of hi
    q2 = r / d
    res = q1 + q2
    err = (q1 - res) + q2  # exact (Fast2Sum, |q1| >= |q2|): q1 + q2 = res + err
    frac, ex = math.frexp(res)
    half_ulp = math.ldexp(1.0, ex - 54)  # half the spacing above |res|
    if abs(frac) == 0.5:
        half_ulp *= 0.5  # a power of two: the spacing below is half
    tol = math.ldexp(abs(res), -90)  # well above the double-double error
    return res, abs(err) + tol < half_ulp


@nb.njit(cache=True)
def parse_table(
    buf: np.ndarray, delimiter: int, n_fields: int
) -> tuple[int, np.ndarray, np.ndarray]:
    """Parse ``buf`` (uint8 bytes) as lines of ``n_fields`` numbers separated by ``delimiter``.

    Accepted: lines ended by ``\\n`` (the last may lack it); fields ``[+-]digits[.digits]`` or
    ``[+-].digits``, each optionally followed by ``[eE][+-]digits``. Anything else (blank lines,
    white space, comments, quotes, ``nan``/``inf``, a line with another field count) makes the
    status :data:`UNSUPPORTED` and the caller uses its careful parser.

    Returns
    -------
    status : :data:`OK` or :data:`UNSUPPORTED`.
    values : (n_lines, n_fields) float64.
    todo : (K, 3) int64, fields to parse with ``float()`` (their values are left 0): the flat
        index into ``values`` and the field's byte range ``[start, stop)``.
    """
    n = buf.shape[0]
    n_lines = 0
    for i in range(n):
        if buf[i] == 10:
            n_lines += 1
    if n > 0 and buf[n - 1] != 10:
        n_lines += 1
    values = np.zeros((n_lines, n_fields))
    none = np.empty((0, 3), np.int64)
    todo = np.empty((64, 3), np.int64)
    n_todo = 0
    pow10 = _POW10
    if n_lines == 0:
        return UNSUPPORTED, values, none
    i = 0
    for line in range(n_lines):
        for field in range(n_fields):
            start = i
            neg = False
            if i < n and (buf[i] == 43 or buf[i] == 45):  # + -
                neg = buf[i] == 45
                i += 1
            m = 0
            n_sig = 0  # significant digits kept in m
            n_digits = 0
            dropped = False  # a non-zero digit beyond 18 significant ones
            scale = 0  # decimal exponent of m's last digit
            while i < n and 48 <= buf[i] <= 57:
                dig = buf[i] - 48
                if n_sig < 18:
                    if m > 0 or dig > 0:
                        m = m * 10 + dig
                        n_sig += 1
                else:
                    scale += 1
                    dropped = dropped or dig > 0
                n_digits += 1
                i += 1
            if i < n and buf[i] == 46:  # .
                i += 1
                while i < n and 48 <= buf[i] <= 57:
                    dig = buf[i] - 48
                    if n_sig < 18:
                        if m > 0 or dig > 0:
                            m = m * 10 + dig
                            n_sig += 1
                        scale -= 1
                    else:
                        dropped = dropped or dig > 0
                    n_digits += 1
                    i += 1
            if n_digits == 0:
                return UNSUPPORTED, values, none
            if i < n and (buf[i] == 101 or buf[i] == 69):  # e E
                i += 1
                eneg = False
                if i < n and (buf[i] == 43 or buf[i] == 45):
                    eneg = buf[i] == 45
                    i += 1
                e = 0
                n_e = 0
                while i < n and 48 <= buf[i] <= 57:
                    if e < 100000:
                        e = e * 10 + (buf[i] - 48)
                    n_e += 1
                    i += 1
                if n_e == 0:
                    return UNSUPPORTED, values, none
                scale += -e if eneg else e
            # the field must end here: a delimiter, or the end of the line on its last field
            if field < n_fields - 1:
                if i >= n or buf[i] != delimiter:
                    return UNSUPPORTED, values, none
            elif i < n and buf[i] != 10:
                return UNSUPPORTED, values, none
            stop = i
            i += 1
            v = 0.0
            exact = True
            if dropped:
                exact = False
            elif m == 0:
                v = 0.0
            elif m < 9007199254740992 and 0 <= scale <= 22:
                v = float(m) * pow10[scale]  # two exact factors: one rounding
            elif m < 9007199254740992 and -22 <= scale < 0:
                v = float(m) / pow10[-scale]  # the same
            elif -22 <= scale < 0:
                v, exact = _divide(m, -scale, pow10)
            else:
                exact = False
            if not exact:
                if n_todo == todo.shape[0]:
                    todo = np.concatenate((todo, np.empty((n_todo, 3), np.int64)))
                todo[n_todo, 0] = line * n_fields + field
                todo[n_todo, 1] = start
                todo[n_todo, 2] = stop
                n_todo += 1
            else:
                values[line, field] = -v if neg else v
    return OK, values, todo[:n_todo]

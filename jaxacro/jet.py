"""Truncated Taylor series (jets) over any number type: floats, Intervals or interval Duals;
docs/validated.md §3.

A :class:`Jet` holds the coefficients u_0 … u_p of u(t0 + s) = Σ u_k s^k. Arithmetic and sin,
cos, arctan follow the usual recurrences (the product by convolution; u/v, sin, cos, arctan from
their differential equations), so that evaluating a field written over ``interval.Ops`` on jets
gives the Taylor coefficients of f(x(t0 + s), t0 + s); with :func:`solution` the Taylor
coefficients of the solution of x' = f(t, x). ``clip`` is smooth only off its kinks: a jet whose
value lies strictly inside (or outside) the limits passes (or becomes constant); one that
straddles a limit raises :class:`NonSmooth` (the caller falls back to a first-order step).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from . import interval as iv
from .errors import SolverError

__all__ = ["Jet", "NonSmooth", "JET_OPS", "solution"]


class NonSmooth(SolverError):
    """A clip whose argument straddles a limit: the field has a kink on the set."""


def _fn(name: str, v):
    """sin/cos/arctan of one coefficient of any type."""
    if isinstance(v, iv.Dual):
        return getattr(v, name)()
    if isinstance(v, iv.Interval):
        return getattr(iv, name)(v)
    return getattr(np, name)(v)


def _bounds(v):
    """(lo, hi) floats of a coefficient's value."""
    if isinstance(v, iv.Dual):
        v = v.value
    if isinstance(v, iv.Interval):
        return np.min(v.lo), np.max(v.hi)
    return np.min(v), np.max(v)


@dataclasses.dataclass(frozen=True, eq=False)
class Jet:
    """Taylor coefficients (u_0, …, u_p) of a function of s at s = 0 (a tuple of numbers)."""

    c: tuple

    __array_ufunc__ = None

    @property
    def order(self) -> int:
        return len(self.c) - 1

    def _lift(self, o) -> Jet:
        return o if isinstance(o, Jet) else Jet((o,) + (0.0,) * self.order)

    def __neg__(self):
        return Jet(tuple(-a for a in self.c))

    def __add__(self, o):
        if not isinstance(o, Jet):
            return Jet((self.c[0] + o,) + self.c[1:])
        return Jet(tuple(a + b for a, b in zip(self.c, o.c)))

    __radd__ = __add__

    def __sub__(self, o):
        return self + (-o)

    def __rsub__(self, o):
        return (-self) + o

    def __mul__(self, o):
        if not isinstance(o, Jet):
            return Jet(tuple(a * o for a in self.c))
        n = min(len(self.c), len(o.c))
        return Jet(tuple(_conv(self.c, o.c, k) for k in range(n)))

    __rmul__ = __mul__

    def __truediv__(self, o):
        if not isinstance(o, Jet):
            return Jet(tuple(a / o for a in self.c))
        n = min(len(self.c), len(o.c))
        q = []
        for k in range(n):
            acc = self.c[k]
            for i in range(1, k + 1):
                acc = acc - o.c[i] * q[k - i]
            q.append(acc / o.c[0])
        return Jet(tuple(q))

    def __rtruediv__(self, o):
        return self._lift(o) / self

    def __pow__(self, n: int):
        if n == 0:
            return self._lift(1.0)
        out = self
        for _ in range(n - 1):
            out = out * self
        return out

    def sincos(self):
        """(sin u, cos u): s_k = (1/k) Σ j u_j c_{k−j}, c_k = −(1/k) Σ j u_j s_{k−j}."""
        s, c = [_fn("sin", self.c[0])], [_fn("cos", self.c[0])]
        for k in range(1, len(self.c)):
            sk = sum((j * self.c[j]) * c[k - j] for j in range(1, k + 1)) / k
            ck = -sum((j * self.c[j]) * s[k - j] for j in range(1, k + 1)) / k
            s.append(sk)
            c.append(ck)
        return Jet(tuple(s)), Jet(tuple(c))

    def arctan(self):
        """a = arctan u: a' (1 + u²) = u', so k a_k v_0 = k u_k − Σ_{j<k} j a_j v_{k−j}."""
        v = 1.0 + self * self
        a = [_fn("arctan", self.c[0])]
        for k in range(1, len(self.c)):
            acc = k * self.c[k]
            for j in range(1, k):
                acc = acc - (j * a[j]) * v.c[k - j]
            a.append(acc / (k * v.c[0]))
        return Jet(tuple(a))

    def clip(self, lo: float, hi: float):
        """clip(u, lo, hi) where it is smooth: u itself strictly inside, the constant limit
        strictly beyond it; :class:`NonSmooth` where u's value straddles a limit."""
        a, b = _bounds(self.c[0])
        if a > lo and b < hi:
            return self
        if b < lo or a > hi:
            return self._lift(lo if b < lo else hi)
        raise NonSmooth(f"clip's argument [{a:.6g}, {b:.6g}] straddles a limit ±{hi:g}")


def _conv(a, b, k):
    acc = a[0] * b[k]
    for i in range(1, k + 1):
        acc = acc + a[i] * b[k - i]
    return acc


JET_OPS = iv.Ops(
    sin=lambda u: u.sincos()[0],
    cos=lambda u: u.sincos()[1],
    arctan=lambda u: u.arctan(),
    clip=lambda u, lo, hi: u.clip(lo, hi),
)


def solution(fn, x0, t0, p: int) -> list:
    """The Taylor coefficients x_0 … x_p of the solution of x' = f(t, x), x(t0) = x0:
    x_{k+1} = f_k / (k + 1), f_k the k-th coefficient of f(x(t0 + s), t0 + s).

    Args:
      fn: the field ``fn(ops, x, t) -> tuple of n numbers``.
      x0: a sequence of n numbers (floats, Intervals or Duals); t0: the time (float/Interval).
      p: the order.
    Returns:
      p + 1 lists of n numbers (the coefficients). Raises NonSmooth where clip straddles.
    """
    n = len(x0)
    xs = [[v] for v in x0]
    for k in range(p):
        t = Jet((t0, 1.0) + (0.0,) * (k - 1)) if k >= 1 else Jet((t0,))
        f = fn(JET_OPS, tuple(Jet(tuple(x)) for x in xs), t)
        for i in range(n):
            xs[i].append(f[i].c[k] / (k + 1))
    return [[xs[i][k] for i in range(n)] for k in range(p + 1)]

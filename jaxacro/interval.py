"""Interval arithmetic in float64 with outward rounding, vectorised; docs/validated.md §1.

An :class:`Interval` is a pair of float64 arrays (lo, hi) of one shape: the set of arrays x with
lo ≤ x ≤ hi elementwise. Every operation returns an enclosure of the exact real result: the
float bounds computed by numpy are moved outward by ``np.nextafter`` (one step for + − × ÷ and
√, which IEEE 754 rounds correctly; a few ulps for exp, arctan, sin, cos and powers, whose libm
and numpy-SIMD versions are accurate to a few ulps; docs/validated.md §1). Division by an
interval that contains 0 is refused (``InputError``): nothing downstream has a use for the whole
line, and a refusal is never silently unsound.

A second type, :class:`Dual`, carries an interval value and an interval gradient (first-order
forward mode on intervals): evaluating a function on a ``Dual`` encloses its value and its
Jacobian over a box, which the validated flow needs (docs/validated.md §3). Where a function is
only Lipschitz (``clip``), the gradient encloses its Clarke generalised gradient, which is what
the mean-value inclusions of docs/validated.md §3 use.

Floats and numpy arrays mix with both types as exact points.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from .errors import InputError

__all__ = [
    "Interval",
    "Dual",
    "Ops",
    "FLOAT_OPS",
    "INTERVAL_OPS",
    "DUAL_OPS",
    "point",
    "around",
    "hull",
    "intersection",
    "width",
    "midpoint",
    "radius",
    "mag",
    "contains",
    "subset",
    "sqrt",
    "exp",
    "sin",
    "cos",
    "arctan",
    "clip",
    "power",
    "stack",
    "matmul",
    "dsum",
]

_TWO_PI = 2.0 * np.pi
# ulps added to the results of libm/numpy transcendentals (their documented error is ≤ 4 ulp) and
# an absolute pad for sin/cos near their zeros (relative ulps of a result ≈ 1e-16 are tiny)
_LIBM_ULPS = 4
_TRIG_ABS = 2.0**-60
# an extremum of sin/cos within this distance outside an interval is treated as inside (a looser,
# never an unsound, enclosure: the test of "is kπ/2 in [lo, hi]" is done in float arithmetic)
_PHASE_MARGIN = 1e-9


def _dn(x):
    return np.nextafter(x, -np.inf)


def _up(x):
    return np.nextafter(x, np.inf)


def _pad(lo, hi, ulps: int, absolute: float = 0.0):
    """(lo, hi) moved outward by ``ulps`` ulps of each bound (and ``absolute``), then one more
    nextafter for the rounding of the padding itself."""
    lo = _dn(lo - ulps * np.abs(np.spacing(lo)) - absolute)
    hi = _up(hi + ulps * np.abs(np.spacing(hi)) + absolute)
    return lo, hi


def _raw(lo, hi) -> Interval:
    """An Interval from float64 arrays known to be ordered (no checks: internal use)."""
    obj = object.__new__(Interval)
    object.__setattr__(obj, "lo", lo)
    object.__setattr__(obj, "hi", hi)
    return obj


@dataclasses.dataclass(frozen=True, eq=False)
class Interval:
    """Intervals [lo, hi] elementwise over arrays (docs/validated.md §1); immutable.

    Constructing one checks that lo and hi are real, broadcast to one shape, hold no NaN and
    satisfy lo ≤ hi (``InputError`` otherwise). Arithmetic with ``+ − * /`` and unary ``−``,
    floats and numpy arrays taken as exact points; ``x[i]`` indexes both bounds.
    """

    lo: np.ndarray
    hi: np.ndarray

    __array_ufunc__ = None  # numpy arrays defer to Interval's reflected operators

    def __post_init__(self):
        try:
            lo, hi = np.broadcast_arrays(
                np.asarray(self.lo, dtype=np.float64), np.asarray(self.hi, dtype=np.float64)
            )
        except (TypeError, ValueError):
            raise InputError(
                f"interval bounds must be real arrays of one shape, got {self.lo!r}, {self.hi!r}"
            ) from None
        if np.any(np.isnan(lo) | np.isnan(hi)):
            raise InputError("interval bounds must not be NaN")
        if np.any(lo > hi):
            raise InputError(f"interval bounds need lo ≤ hi, got lo {lo} > hi {hi}")
        object.__setattr__(self, "lo", lo.copy())
        object.__setattr__(self, "hi", hi.copy())

    @property
    def shape(self) -> tuple:
        return self.lo.shape

    def __getitem__(self, i) -> Interval:
        return _raw(self.lo[i], self.hi[i])

    def __repr__(self) -> str:
        return f"Interval(lo={self.lo!r}, hi={self.hi!r})"

    def __neg__(self) -> Interval:
        return _raw(-self.hi, -self.lo)

    def __add__(self, other):
        o = _coerce(other)
        if o is NotImplemented:
            return o
        return _raw(_dn(self.lo + o.lo), _up(self.hi + o.hi))

    __radd__ = __add__

    def __sub__(self, other):
        o = _coerce(other)
        if o is NotImplemented:
            return o
        return _raw(_dn(self.lo - o.hi), _up(self.hi - o.lo))

    def __rsub__(self, other):
        o = _coerce(other)
        if o is NotImplemented:
            return o
        return o - self

    def __mul__(self, other):
        o = _coerce(other)
        if o is NotImplemented:
            return o
        p = (self.lo * o.lo, self.lo * o.hi, self.hi * o.lo, self.hi * o.hi)
        return _raw(_dn(np.minimum.reduce(p)), _up(np.maximum.reduce(p)))

    __rmul__ = __mul__

    def __truediv__(self, other):
        o = _coerce(other)
        if o is NotImplemented:
            return o
        if np.any((o.lo <= 0) & (o.hi >= 0)):
            raise InputError(
                "interval division by an interval that contains 0 (the quotient would be "
                "unbounded): narrow the divisor's box"
            )
        p = (self.lo / o.lo, self.lo / o.hi, self.hi / o.lo, self.hi / o.hi)
        return _raw(_dn(np.minimum.reduce(p)), _up(np.maximum.reduce(p)))

    def __rtruediv__(self, other):
        o = _coerce(other)
        if o is NotImplemented:
            return o
        return o / self

    def __pow__(self, n):
        return power(self, n)


def _coerce(v):
    """An Interval from an Interval or an exact real point (float, int, numpy array); a Dual or
    anything else: NotImplemented (so that Python tries the other operand's method)."""
    if isinstance(v, Interval):
        return v
    if isinstance(v, (bool, np.bool_)) or isinstance(v, Dual):
        return NotImplemented
    if isinstance(v, (int, float, np.integer, np.floating, np.ndarray)):
        a = np.asarray(v, dtype=np.float64)
        return _raw(a, a)
    return NotImplemented


def point(x) -> Interval:
    """The degenerate interval [x, x] (x exact: float64 values)."""
    return Interval(x, x)


def around(center, rad) -> Interval:
    """[center − rad, center + rad], outward rounded (rad ≥ 0)."""
    c, r = np.asarray(center, dtype=np.float64), np.asarray(rad, dtype=np.float64)
    if np.any(~(r >= 0)):
        raise InputError(f"interval radius must be ≥ 0, got {r}")
    return Interval(_dn(c - r), _up(c + r))


def _iv(x) -> Interval:
    o = _coerce(x)
    if o is NotImplemented:
        raise InputError(f"expected an Interval or real numbers, got {type(x).__name__}")
    return o


def hull(a, b) -> Interval:
    """The smallest interval holding both a and b (elementwise)."""
    a, b = _iv(a), _iv(b)
    return _raw(np.minimum(a.lo, b.lo), np.maximum(a.hi, b.hi))


def intersection(a, b) -> Interval:
    """a ∩ b elementwise; ``InputError`` where they are disjoint (use :func:`subset` to test)."""
    a, b = _iv(a), _iv(b)
    lo, hi = np.maximum(a.lo, b.lo), np.minimum(a.hi, b.hi)
    if np.any(lo > hi):
        raise InputError("the intervals do not intersect")
    return _raw(lo, hi)


def width(x) -> np.ndarray:
    """hi − lo, rounded up (an upper bound of the exact width)."""
    x = _iv(x)
    return _up(x.hi - x.lo)


def midpoint(x) -> np.ndarray:
    """A float inside each interval, (lo + hi)/2 (clipped into [lo, hi] against rounding)."""
    x = _iv(x)
    return np.clip(0.5 * x.lo + 0.5 * x.hi, x.lo, x.hi)


def radius(x) -> np.ndarray:
    """An upper bound of max(hi − m, m − lo) for m = :func:`midpoint`."""
    x = _iv(x)
    m = midpoint(x)
    return _up(np.maximum(_up(x.hi - m), _up(m - x.lo)))


def mag(x) -> np.ndarray:
    """max |x| over the interval: max(|lo|, |hi|) (exact)."""
    x = _iv(x)
    return np.maximum(np.abs(x.lo), np.abs(x.hi))


def contains(x, v) -> np.ndarray:
    """Whether the real values v lie in x (elementwise, broadcasting)."""
    x = _iv(x)
    v = np.asarray(v, dtype=np.float64)
    return (x.lo <= v) & (v <= x.hi)


def subset(a, b) -> bool:
    """Whether a ⊆ b in every component."""
    a, b = _iv(a), _iv(b)
    return bool(np.all((b.lo <= a.lo) & (a.hi <= b.hi)))


def sqrt(x) -> Interval:
    """√x (correctly rounded by IEEE 754, then one ulp out); ``InputError`` if x has values < 0."""
    x = _iv(x)
    if np.any(x.lo < 0):
        raise InputError("interval sqrt of negative values")
    return _raw(np.maximum(_dn(np.sqrt(x.lo)), 0.0), _up(np.sqrt(x.hi)))


def exp(x) -> Interval:
    """e^x (monotone; libm's value padded by a few ulps)."""
    x = _iv(x)
    lo, hi = _pad(np.exp(x.lo), np.exp(x.hi), _LIBM_ULPS)
    return _raw(np.maximum(lo, 0.0), hi)


def arctan(x) -> Interval:
    """arctan x (monotone; libm's value padded by a few ulps)."""
    x = _iv(x)
    return _raw(*_pad(np.arctan(x.lo), np.arctan(x.hi), _LIBM_ULPS))


def _touches(x: Interval, phase: float) -> np.ndarray:
    """Whether x holds a point phase + 2πk (tested with a margin: never a false 'no')."""
    k_lo = np.ceil((x.lo - _PHASE_MARGIN - phase) / _TWO_PI)
    k_hi = np.floor((x.hi + _PHASE_MARGIN - phase) / _TWO_PI)
    return k_lo <= k_hi


def _trig(x, fn, peak: float, trough: float) -> Interval:
    """fn = sin or cos over each interval: the hull of the end values, extended to +1 where a
    maximum (peak + 2πk) and to −1 where a minimum (trough + 2πk) lies inside; [−1, 1] for a
    width ≥ 2π (docs/validated.md §1)."""
    x = _iv(x)
    a, b = fn(x.lo), fn(x.hi)
    lo, hi = _pad(np.minimum(a, b), np.maximum(a, b), _LIBM_ULPS, _TRIG_ABS)
    wide = (x.hi - x.lo) >= _TWO_PI
    hi = np.where(wide | _touches(x, peak), 1.0, np.minimum(hi, 1.0))
    lo = np.where(wide | _touches(x, trough), -1.0, np.maximum(lo, -1.0))
    return _raw(lo, hi)


def sin(x) -> Interval:
    """sin x over each interval, extrema inside included."""
    return _trig(x, np.sin, 0.5 * np.pi, -0.5 * np.pi)


def cos(x) -> Interval:
    """cos x over each interval, extrema inside included."""
    return _trig(x, np.cos, 0.0, np.pi)


def clip(x, lo: float, hi: float) -> Interval:
    """The clipped values min(max(x, lo), hi): the clipped interval (clip is monotone, exact)."""
    x = _iv(x)
    return _raw(np.clip(x.lo, lo, hi), np.clip(x.hi, lo, hi))


def power(x, n: int) -> Interval:
    """x**n for an integer n ≥ 0 (even n: the minimum 0 where x holds 0)."""
    x = _iv(x)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise InputError(f"interval power needs an integer exponent ≥ 0, got {n!r}")
    n = int(n)
    if n == 0:
        one = np.ones_like(x.lo)
        return _raw(one, one.copy())
    a, b = x.lo**n, x.hi**n
    lo, hi = _pad(np.minimum(a, b), np.maximum(a, b), 2)
    if n % 2 == 0:
        lo = np.where((x.lo <= 0) & (x.hi >= 0), 0.0, np.maximum(lo, 0.0))
    return _raw(lo, hi)


def stack(items, axis: int = 0) -> Interval:
    """Intervals (or exact points) of one shape stacked along a new axis."""
    ivs = [_iv(v) for v in items]
    return _raw(np.stack([v.lo for v in ivs], axis), np.stack([v.hi for v in ivs], axis))


def dsum(x, axis: int = -1) -> Interval:
    """The sum along ``axis``, one outward-rounded addition at a time."""
    x = _iv(x)
    lo, hi = np.moveaxis(x.lo, axis, 0), np.moveaxis(x.hi, axis, 0)
    acc = _raw(lo[0], hi[0])
    for i in range(1, lo.shape[0]):
        acc = acc + _raw(lo[i], hi[i])
    return acc


def matmul(a, b) -> Interval:
    """The matrix product a @ b of interval (or exact) matrices/vectors: an enclosure of
    {A B : A ∈ a, B ∈ b}."""
    a, b = _iv(a), _iv(b)
    if a.lo.ndim == 1:
        return dsum(a * b, axis=0) if b.lo.ndim == 1 else matmul(a[None, :], b)[0]
    if b.lo.ndim == 1:
        return dsum(a * b[None, :], axis=1)
    # (n, k) @ (k, m): products (n, k, m), summed over k
    return dsum(a[:, :, None] * b[None, :, :], axis=1)


# --------------------------------------------------------------------------------------------
# First-order forward mode on intervals: value and gradient enclosures


@dataclasses.dataclass(frozen=True, eq=False)
class Dual:
    """An interval value with an interval gradient: f(X) ∋ f(x) and ∂f(X) ∋ ∇f(x) for x ∈ X
    (Clarke's generalised gradient where f is only Lipschitz); docs/validated.md §3.

    value: an Interval of shape s; grad: an Interval of shape s + (n,) (n variables).
    """

    value: Interval
    grad: Interval

    __array_ufunc__ = None

    @staticmethod
    def variables(x: Interval) -> list[Dual]:
        """The n components of a box x (shape (n,)) as independent variables."""
        n = x.shape[0]
        eye = np.eye(n)
        return [Dual(x[i], point(eye[i])) for i in range(n)]

    def _lift(self, other):
        if isinstance(other, Dual):
            return other
        o = _coerce(other)
        if o is NotImplemented:
            return o
        z = np.zeros(o.shape + self.grad.shape[-1:])
        return Dual(o, point(z))

    def _scale(self, g: Interval, s: Interval) -> Interval:
        """The gradient g scaled by the value-shaped factor s (broadcast over the last axis)."""
        return g * _raw(s.lo[..., None], s.hi[..., None])

    def __neg__(self):
        return Dual(-self.value, -self.grad)

    def __add__(self, other):
        o = self._lift(other)
        if o is NotImplemented:
            return o
        return Dual(self.value + o.value, self.grad + o.grad)

    __radd__ = __add__

    def __sub__(self, other):
        o = self._lift(other)
        if o is NotImplemented:
            return o
        return Dual(self.value - o.value, self.grad - o.grad)

    def __rsub__(self, other):
        o = self._lift(other)
        if o is NotImplemented:
            return o
        return o - self

    def __mul__(self, other):
        o = self._lift(other)
        if o is NotImplemented:
            return o
        return Dual(
            self.value * o.value, self._scale(self.grad, o.value) + self._scale(o.grad, self.value)
        )

    __rmul__ = __mul__

    def __truediv__(self, other):
        o = self._lift(other)
        if o is NotImplemented:
            return o
        q = self.value / o.value
        return Dual(q, self._scale(self.grad - self._scale(o.grad, q), 1.0 / o.value))

    def __rtruediv__(self, other):
        o = self._lift(other)
        if o is NotImplemented:
            return o
        return o / self

    def __pow__(self, n):
        if n == 0:
            return self._lift(power(self.value, 0))
        return Dual(power(self.value, n), self._scale(self.grad, n * power(self.value, n - 1)))

    def sin(self):
        return Dual(sin(self.value), self._scale(self.grad, cos(self.value)))

    def cos(self):
        return Dual(cos(self.value), self._scale(self.grad, -sin(self.value)))

    def arctan(self):
        return Dual(arctan(self.value), self._scale(self.grad, 1.0 / (1.0 + power(self.value, 2))))

    def clip(self, lo: float, hi: float):
        """clip(f): value clipped; gradient ∇f inside (lo, hi), 0 outside, hull(0, ∇f) where the
        value straddles a bound (Clarke's generalised gradient of the kink)."""
        v = self.value
        inside = (v.lo > lo) & (v.hi < hi)
        outside = (v.hi < lo) | (v.lo > hi)
        s_lo = np.where(inside, 1.0, 0.0)
        s_hi = np.where(outside, 0.0, 1.0)
        return Dual(clip(v, lo, hi), self._scale(self.grad, _raw(s_lo, s_hi)))


class Ops(NamedTuple):
    """The non-arithmetic functions a field needs, for one kind of number (floats, intervals,
    duals): the field is written once over an ``Ops`` (docs/validated.md §2)."""

    sin: object
    cos: object
    arctan: object
    clip: object  # clip(x, lo, hi)


FLOAT_OPS = Ops(sin=np.sin, cos=np.cos, arctan=np.arctan, clip=np.clip)
INTERVAL_OPS = Ops(sin=sin, cos=cos, arctan=arctan, clip=clip)
DUAL_OPS = Ops(
    sin=lambda x: x.sin(),
    cos=lambda x: x.cos(),
    arctan=lambda x: x.arctan(),
    clip=lambda x, lo, hi: x.clip(lo, hi),
)

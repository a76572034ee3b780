"""A validated one-step enclosure of the flow of x' = f(t, x): the a-priori enclosure by
inflation (step halving when it fails), a Taylor step of order p in mean-value form with its
Lagrange remainder on the a-priori box (order 1 with a Clarke mean-value remainder where the
field has a kink), and Lohner's QR re-orientation of the set; docs/validated.md §3.

The field is given once, as ``fn(ops, x, t) -> tuple of n numbers`` over an
``interval.Ops`` namespace (``walking.closedloop.field`` is one): this module evaluates it on
intervals (the field over a box), on interval duals (the field and its Jacobian in (x, t)) and
on jets of both (``jaxacro.jet``: the Taylor coefficients of the solution).

The set at a time is a parallelepiped ``c + A r``, r ∈ R (:class:`Set`): c an interval vector
(a point up to rounding), A a float matrix, R an interval vector; its box hull
:func:`box` = c + A R.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from . import interval as iv
from . import jet
from .errors import InputError, SolverError

__all__ = [
    "EnclosureError",
    "Set",
    "StepInfo",
    "initial_set",
    "box",
    "apriori",
    "step",
    "step_parts",
    "inverse_bound",
    "inverse_pad",
]


class EnclosureError(SolverError):
    """No a-priori enclosure was found, even after halving the step: the set is too wide (or
    the field's divisor reaches 0 on it) for a validated step."""


# how often the a-priori box is inflated before the step is halved, and how often it is halved
_INFLATIONS = 12
_HALVINGS = 8


class Set(NamedTuple):
    """The parallelepiped {c + A r : r ∈ R}: c an Interval (n,), A float (n, n), R an Interval
    (n,)."""

    c: iv.Interval
    A: np.ndarray
    R: iv.Interval


class StepInfo(NamedTuple):
    """What one validated step did: the a-priori box B (Interval (n,)), the number of halvings
    of the requested step, the width of the remainder term (the largest component) and whether
    (part of) it fell back to first order (the clip's kink on the set)."""

    B: iv.Interval
    halvings: int
    remainder_width: float
    first_order: bool


def initial_set(x0: iv.Interval) -> Set:
    """The box x0 as a Set: c its midpoint, A = I, R = x0 − c."""
    c = iv.point(iv.midpoint(x0))
    return Set(c=c, A=np.eye(x0.shape[0]), R=x0 - c)


def box(s: Set) -> iv.Interval:
    """The box hull c + A R of a Set."""
    return s.c + iv.matmul(s.A, s.R)


def _eval(fn, x: iv.Interval, t: iv.Interval) -> iv.Interval:
    n = x.shape[0]
    return iv.stack(fn(iv.INTERVAL_OPS, tuple(x[i] for i in range(n)), t))


def _jacobian(fn, x: iv.Interval, t: iv.Interval):
    """(f(t, x), ∂f/∂(x, t)) enclosed over the box: Intervals (n,) and (n, n + 1)."""
    n = x.shape[0]
    v = iv.Dual.variables(iv.stack([*(x[i] for i in range(n)), t]))
    out = fn(iv.DUAL_OPS, tuple(v[:n]), v[n])
    return iv.stack([o.value for o in out]), iv.stack([o.grad for o in out])


def _inflate(b: iv.Interval) -> iv.Interval:
    m = iv.midpoint(b)
    return iv.around(m, 1.5 * iv.radius(b) + 1e-15 * (1.0 + np.abs(m)))


def apriori(fn, x: iv.Interval, t_span: iv.Interval, h: float):
    """A box B with x + [0, h] f(t_span, B) ⊆ B (then every solution from x stays in B over the
    step, by Picard's operator on C([t, t + h], B)), or None if inflation finds none
    (docs/validated.md §3).

    Returns the tighter x + [0, h] f(t_span, B), which encloses the solutions too.
    """
    hs = iv.Interval(0.0, h)
    try:
        b = x + hs * _eval(fn, x, t_span)
        for _ in range(_INFLATIONS):
            trial = _inflate(b)
            b = x + hs * _eval(fn, trial, t_span)
            if iv.subset(b, trial):
                return b
    except InputError:  # the field's divisor (α, det D) touched 0 on the trial box
        return None
    return None


def _remainder(fn, b: iv.Interval, t_span: iv.Interval, h: iv.Interval) -> iv.Interval:
    """The remainder r of x(t+h) = x(t) + h f(t, x(t)) + r, r = ∫ (f(s, x(s)) − f(t, x(t))) ds
    ∈ h²/2 (J_x(B) f(B) + J_t(B)): Clarke's mean value theorem on the segment from (t, x(t)) to
    (s, x(s)), which lies in t_span × B (docs/validated.md §3)."""
    n = b.shape[0]
    fb, jb = _jacobian(fn, b, t_span)
    return (0.5 * h**2) * (iv.matmul(jb[:, :n], fb) + jb[:, n])


def _first_order(fn, s: Set, x: iv.Interval, b: iv.Interval, t0, t_span, h):
    """y, M of x(t0 + h) ∈ y + M r: the Taylor polynomial T(x) = x + h f(t0, x) in mean-value
    form over the set, plus the remainder on B (sound where the field is only Lipschitz)."""
    n = x.shape[0]
    rem = _remainder(fn, b, t_span, h)
    fc = _eval(fn, s.c, t0)
    _, jx = _jacobian(fn, x, t0)
    y = s.c + h * fc + rem
    return y, iv.point(np.eye(n)) + h * jx[:, :n], rem


def _lagrange_remainder(fn, b: iv.Interval, t_span: iv.Interval, h: iv.Interval, p: int):
    """h^{p+1} x_{p+1}(ξ) ∈ h^{p+1} x_{p+1}(t_span, B): the (p+1)-th Taylor coefficient of the
    solution, computed by jets from the state box B over the time span (docs/validated.md §3)."""
    cb = jet.solution(fn, tuple(b[i] for i in range(b.shape[0])), t_span, p + 1)[p + 1]
    return iv.stack(cb) * h ** (p + 1)


def _grad(v, n: int) -> iv.Interval:
    return v.grad if isinstance(v, iv.Dual) else iv.point(np.zeros(n))


def _taylor(fn, s: Set, x: iv.Interval, b: iv.Interval, t0, t_span, h, p: int):
    """y, M of x(t0 + h) ∈ y + M r for the Taylor polynomial of order p: its value at the
    centre, its Jacobian over the set (jets of interval duals) and the Lagrange remainder
    h^{p+1} x_{p+1}(B) (the coefficient of the solution through B over t_span). Raises
    jet.NonSmooth where the clip straddles a limit on the set."""
    n = x.shape[0]
    rem = _lagrange_remainder(fn, b, t_span, h, p)
    cc = jet.solution(fn, tuple(s.c[i] for i in range(n)), t0, p)
    cx = jet.solution(fn, tuple(iv.Dual.variables(x)), t0, p)
    y, m = iv.stack(cc[p]), iv.stack([_grad(v, n) for v in cx[p]])
    for k in range(p - 1, -1, -1):  # Horner in h
        y = iv.stack(cc[k]) + h * y
        m = iv.stack([_grad(v, n) for v in cx[k]]) + h * m
    return y + rem, m, rem


def inverse_bound(q: np.ndarray, p: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """(P, ε): a float inverse P of q (``np.linalg.inv(q)`` unless given) and ε ≥ ‖I − Pq‖∞,
    outward rounded. With E = I − Pq, q⁻¹ = (I − E)⁻¹P, so for ε < 1 q⁻¹u ∈ Pu + [−1, 1]
    ε/(1 − ε)‖Pu‖∞ (:func:`inverse_pad`)."""
    p = np.linalg.inv(q) if p is None else p
    e = iv.point(np.eye(q.shape[0])) - iv.matmul(p, q)
    return p, float(np.max(iv.dsum(iv.Interval(0.0, iv.mag(e)), axis=1).hi))


def inverse_pad(size: float, eps: float) -> float:
    """size·ε/(1 − ε) rounded up: the pad that :func:`inverse_bound`'s ε adds to Pu when
    size ≥ ‖Pu‖∞."""
    pad = size * eps / (1.0 - eps)
    return float(np.nextafter(pad * (1 + 1e-12), np.inf))


FRAMES = ("qr", "parallelepiped")
_PARALLELEPIPED_COND = 1e6  # a parallelepiped frame more ill-conditioned than this: QR


def _reorient(m: iv.Interval, r: iv.Interval, y: iv.Interval, frame: str = "qr") -> Set:
    """The set y + m r (r ∈ R) as c' + A' r', r' ⊇ A'⁻¹(y + m r − c'). A' = Q of the QR of
    mid(m), its columns sorted by their length times the width of r (Lohner's QR method), or
    with ``frame="parallelepiped"`` mid(m) itself (the linear part carried without wrapping:
    r' ≈ r plus the nonlinear and remainder terms; docs/validated.md §6), QR where mid(m) is
    ill-conditioned (cond > 1e6)."""
    mm = iv.midpoint(m)
    if frame == "parallelepiped" and np.linalg.cond(mm) < _PARALLELEPIPED_COND:
        q = mm
    else:
        order = np.argsort(-np.linalg.norm(mm, axis=0) * iv.width(r))
        q, _ = np.linalg.qr(mm[:, order])
    p, eps = inverse_bound(q)
    if not eps < 0.5:
        raise InputError(f"the set's orientation matrix is singular (‖I − P Q‖ = {eps:.3g})")
    c_new = iv.point(iv.midpoint(y))
    r0 = iv.matmul(iv.matmul(p, m), r) + iv.matmul(p, y - c_new)
    pad = inverse_pad(float(np.max(iv.mag(r0))), eps)
    return Set(c=c_new, A=q, R=r0 + iv.Interval(-pad, pad))


def step_parts(fn, s: Set, t0: iv.Interval, h: iv.Interval, order: int):
    """The parts of one validated step before its re-orientation: (y, J, B, rem, order used)
    with x(t0 + h) ∈ y + J (x(t0) − c) for every x(t0) in the set (J an interval matrix, B the
    a-priori box, rem the remainder term), or None when the a-priori enclosure fails. Order
    > 1 falls back to 1 where the field has a kink (docs/validated.md §3)."""
    x = box(s)
    t_span = iv.hull(t0, t0 + h)
    b = apriori(fn, x, t_span, float(h.hi))
    if b is None:
        return None
    used = order
    try:
        if order == 1:
            raise jet.NonSmooth("first order asked for")
        y, dt, rem = _taylor(fn, s, x, b, t0, t_span, h, order)
    except jet.NonSmooth:
        used = 1
        y, dt, rem = _first_order(fn, s, x, b, t0, t_span, h)
    return y, dt, b, rem, used


def _one_step(fn, s: Set, t0: iv.Interval, h: iv.Interval, order: int, frame: str = "qr"):
    """One step of length h from time t0: (Set, B, remainder width, order used), or None when
    the a-priori enclosure fails."""
    parts = step_parts(fn, s, t0, h, order)
    if parts is None:
        return None
    y, dt, b, rem, used = parts
    m = iv.matmul(dt, s.A)
    return _reorient(m, s.R, y, frame), b, float(np.max(iv.width(rem))), used


def step(
    fn, s: Set, t0: iv.Interval, h: iv.Interval, order: int = 1, halvings: int = 0, frame="qr"
):
    """A validated enclosure of the flow over one step [t0, t0 + h] (docs/validated.md §3).

    Args:
      fn: the field, ``fn(ops, x, t) -> tuple of n numbers``.
      s: the set at t0 (a :class:`Set`); t0, h: Intervals (the start time and the length).
      order: the Taylor order p (1: the first-order step with its remainder on B, sound at the
        clip's kink; p > 1: jets, falling back to 1 on a step whose set meets the kink).
      frame: the new set's orientation, "qr" (Lohner's QR) or "parallelepiped" (mid of the
        set's new matrix, QR where it is ill-conditioned; docs/validated.md §6).
    Returns:
      (Set at t0 + h, StepInfo). When the a-priori enclosure fails, the step is halved (up to
      ``_HALVINGS`` times); beyond that :class:`EnclosureError`.
    """
    if frame not in FRAMES:
        raise InputError(f"frame must be one of {FRAMES}, got {frame!r}")
    out = _one_step(fn, s, t0, h, order, frame)
    if out is not None:
        s_new, b, rw, used = out
        return s_new, StepInfo(B=b, halvings=halvings, remainder_width=rw, first_order=used == 1)
    if halvings >= _HALVINGS:
        w = float(np.max(iv.width(box(s))))
        raise EnclosureError(
            f"no a-priori enclosure after {halvings} halvings of the step (set width {w:.3g}): "
            "the set is too wide for a validated step"
        )
    half = 0.5 * h
    s_mid, i1 = step(fn, s, t0, half, order, halvings + 1, frame)
    s_end, i2 = step(fn, s_mid, t0 + half, half, order, halvings + 1, frame)
    return s_end, StepInfo(
        B=iv.hull(i1.B, i2.B),
        halvings=max(i1.halvings, i2.halvings),
        remainder_width=max(i1.remainder_width, i2.remainder_width),
        first_order=i1.first_order or i2.first_order,
    )

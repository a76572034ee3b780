"""A proof on the real step map of the walker: a region R = {eᵀPe ≤ 1} of post-impact errors
e = x⁺ − x* and λ < 1 such that from every start in R the real closed loop (full dynamics,
saturated torque, the controller on its clock, the guard of SPEC §11 with its step_min, the
impact map, the relabelling) completes the step with no flag, touches down transversally and
lands in λ²R = {eᵀPe ≤ λ²}; every part in outward-rounded interval arithmetic
(docs/validated.md §6).

The argument, for S₀ = {x* + A₀r : ‖r‖₂ ≤ ρ₀} ⊇ x* + R (P = V Λ Vᵀ, A₀ = V Λ^{-½}, checked):

1. **Within the step** (docs/validated.md §3–§4, §6.1): the region is carried as a doubleton
   set c + A(r + s) (:class:`DSet`, :func:`dstep`: the validated order-6 Taylor step of
   ``jaxacro.flow`` in the parallelepiped frame, the region's coordinates r kept apart from
   the accumulated box S) cell by cell of the gait's grid; every step's a-priori
   box B (which holds every trajectory over the step) is checked: the guard
   g = max(h, step_min − x_sw) > 0 on B (no touchdown, scuffs included), |q1| < π/2 and
   |s(q)| ≥ s_min (no flag). The saturation's kink is handled by the flow (a jet of the clip
   straddling ±u_max falls back to the Clarke first-order step).
2. **The touchdown** (:func:`touchdown`): where g > 0 cannot be shown on a step, the step is
   halved (down to h_g/2^levels); then from the set X at t_a, an a-priori box B_w of every
   trajectory over [t_a, t_a + Δ] with x_sw − step_min > 0 (g = h on it), ḣ = ∇h·f < 0 on it
   (bounded away from 0: transversal), h > 0 on X and h(X)/|ḣ| ≤ Δ: each trajectory crosses
   g = 0 once, first, in the window. The pre-impact state in mean-value form:
   x⁻ = x_a + τ f̃, τ = −h(x_a)/(∇h(ζ)·f̃), f̃ ∈ F(B_w), so
   x⁻ ∈ c − F h(c)/D + [I − F ∇h(X)ᵀ/D] A R  (x_a = c + A r, r ∈ R, D = ∇h(B_w)·F(B_w)).
3. **The impact and the relabelling** (:func:`impact_map`) written over +−×÷ and sin/cos, on
   intervals and interval duals: Δ(x⁻) ∈ Δ(x̂) + DΔ(X⁻)(x⁻ − x̂), and F_y > 0, ẏ_f⁺ > 0 on X⁻.
4. **The contraction** (:func:`contraction`): w = A₀⁻¹(Δ(x⁻) − x*) bounded over the ball of r
   (a float inverse of A₀ with the bound on I − P̃A₀, the spectral norm checked by an interval
   Cholesky factorisation), eᵀPe ≤ ρ₁²‖w‖² with A₀ᵀPA₀ ⪯ ρ₁² I checked by Gershgorin,
   λ = ρ₁ sup ‖w‖₂ < 1.
"""

from __future__ import annotations

import json
import time
from fractions import Fraction
from typing import NamedTuple

import numpy as np
import scipy.linalg as sla

from .. import flow
from .. import interval as iv
from .. import validate as V
from ..errors import InputError, Status
from . import certify, poincare
from . import closedloop as CL
from .evidence import radius_delta as _radius_delta
from .gait import Gait
from .impact import default_step_min

__all__ = [
    "Proof",
    "Landing",
    "Window",
    "DSet",
    "dstep",
    "land",
    "contraction",
    "spectral_bound",
    "impact_map",
    "touchdown",
    "prove",
    "attempt",
    "Attempt",
    "first_order_metric",
    "region_of_radius",
    "prove_radius",
    "ARITHMETIC",
]

S_MIN = 1e-3  # |s(q)| below it is the walker's 'singular' flag (WalkConfig.s_min)
T_MAX = 1.5  # touchdown must come before T_MAX · T (WalkConfig.t_max)
ORDER = 6  # Taylor order of the validated steps (docs/validated.md §4)
LEVELS = 12  # halvings of a gait cell near the touchdown
FRAME = "doubleton"  # the flow's set orientation (flow.step; docs/validated.md §6)
PAD = 1e-8  # ρ₀ = ρ₁ = 1 + PAD: A₀ᵀPA₀ = I up to rounding, checked
ARITHMETIC = (
    "float64 intervals with outward rounding (jaxacro.interval; libm's sin, cos, arctan, exp "
    "assumed accurate to 4 ulps, padded), order-6 Taylor/Lohner steps with Lagrange remainders "
    "on a-priori boxes"
)
_PI = iv.Interval(np.nextafter(np.pi, -np.inf), np.nextafter(np.pi, np.inf))


class Proof(NamedTuple):
    """The outcome of :func:`prove` (docs/validated.md §6).

    status: "proved" (every part validated and λ < 1), "numerical" (λ < 1 but some part rests
    on unvalidated numerics, named in ``assumptions``), "failed" (a check did not close:
    ``message``), "infeasible" (no region to prove); P (4, 4): R = {eᵀPe ≤ 1}; lam: λ (√ of the
    largest eᵀPe of an image, an upper bound; inf when not reached); radius_delta: the δ-box
    radius inside R (``evidence.radius_delta``); n_boxes: sets the region was covered by;
    seconds; arithmetic (one line); assumptions (empty for proved); message: where and why it
    stopped, or the enclosures' summary; t_touchdown: (lo, hi) of the touchdown time.
    """

    status: Status
    P: np.ndarray
    lam: float
    radius_delta: float
    n_boxes: int
    seconds: float
    arithmetic: str
    assumptions: tuple
    message: str = ""
    t_touchdown: tuple = (float("nan"), float("nan"))

    def as_json(self) -> dict:
        """{status, P, lambda, radius_delta, n_boxes, seconds, arithmetic, assumptions}."""
        return {
            "status": str(self.status),
            "P": np.asarray(self.P, dtype=float).tolist(),
            "lambda": float(self.lam),
            "radius_delta": float(self.radius_delta),
            "n_boxes": int(self.n_boxes),
            "seconds": float(self.seconds),
            "arithmetic": str(self.arithmetic),
            "assumptions": [str(a) for a in self.assumptions],
        }

    def dumps(self) -> str:
        return json.dumps(self.as_json())


# --------------------------------------------------------------------------------------------
# The geometry of the guard and the impact map, over +−×÷ and an Ops namespace


class _Geometry(NamedTuple):
    """The walker's parameters in one kind of number (floats or point Intervals)."""

    m: object
    l: object
    b: object
    a: object
    I_c: object
    m_H: object


def _geometry(w, intervals: bool) -> _Geometry:
    conv = iv.point if intervals else float
    m, l_, b, ic, mh = (conv(float(getattr(w, f))) for f in ("m", "l", "b", "I_c", "m_H"))
    return _Geometry(m=m, l=l_, b=b, a=l_ - b, I_c=ic, m_H=mh)


def _height(ops, geo: _Geometry, q1, q2):
    """h = l (cos q1 + cos(q1 + q2)) and its gradient (∂/∂q1, ∂/∂q2)."""
    s1, s12 = ops.sin(q1), ops.sin(q1 + q2)
    h = geo.l * (ops.cos(q1) + ops.cos(q1 + q2))
    return h, (-geo.l * (s1 + s12), -geo.l * s12)


def _ahead(ops, geo: _Geometry, q1, q2):
    """x_sw = l (sin q1 + sin(q1 + q2))."""
    return geo.l * (ops.sin(q1) + ops.sin(q1 + q2))


def _solve(A, B):
    """X with A X = B by Gaussian elimination without pivoting (A symmetric positive definite:
    the pivots are positive), A n×n and B n×k as nested lists of numbers."""
    n, k = len(A), len(B[0])
    A = [list(r) for r in A]
    B = [list(r) for r in B]
    for i in range(n):
        for j in range(i + 1, n):
            f = A[j][i] / A[i][i]
            A[j] = [A[j][c] - f * A[i][c] for c in range(n)]
            B[j] = [B[j][c] - f * B[i][c] for c in range(k)]
    X = [[None] * k for _ in range(n)]
    for i in range(n - 1, -1, -1):
        for c in range(k):
            acc = B[i][c]
            for j in range(i + 1, n):
                acc = acc - A[i][j] * X[j][c]
            X[i][c] = acc / A[i][i]
    return X


def impact_map(ops, geo: _Geometry, x, pi):
    """The plastic impact and the relabelling of SPEC §11 (``walking.impact.impact_full``) over
    +−×÷ and ``ops`` (floats, Intervals, interval Duals): (x⁺ (4,), F (2,), lift-off (2,)).

    D_e (q̇_e⁺ − q̇_e⁻) = Eᵀ F, E q̇_e⁺ = 0 solved as q̇_e⁺ = q̇_e⁻ + Y F, Y = D_e⁻¹Eᵀ,
    F = −(E Y)⁻¹ E q̇_e⁻; q⁺ = (q1 + q2 − π, 2π − q2), q̇⁺ = (q̇1⁺ + q̇2⁺, −q̇2⁺); pi: π (an
    enclosing Interval for intervals)."""
    q1, q2, dq1, dq2 = x
    s1, c1 = ops.sin(q1), ops.cos(q1)
    s12, c12 = ops.sin(q1 + q2), ops.cos(q1 + q2)
    m, l_, b, a = geo.m, geo.l, geo.b, geo.a
    zero, one = 0.0 * c1, 1.0 + 0.0 * c1
    # Jacobians (rows x, y; columns q1, q2, x_f, y_f) of the COMs and of the swing foot
    bodies = (
        (m, ((a * c1, zero, one, zero), (-(a * s1), zero, zero, one))),
        (geo.m_H, ((l_ * c1, zero, one, zero), (-(l_ * s1), zero, zero, one))),
        (
            m,
            (
                (l_ * c1 + b * c12, b * c12, one, zero),
                (-(l_ * s1) - b * s12, -(b * s12), zero, one),
            ),
        ),
    )
    E = ((l_ * c1 + l_ * c12, l_ * c12, one, zero), (-(l_ * s1) - l_ * s12, -(l_ * s12), zero, one))
    rot = ((1.0, 0.0, 0.0, 0.0), (1.0, 1.0, 0.0, 0.0))
    De = [[None] * 4 for _ in range(4)]
    for i in range(4):
        for j in range(4):
            acc = geo.I_c * (rot[0][i] * rot[0][j] + rot[1][i] * rot[1][j]) + zero
            for mass, J in bodies:
                acc = acc + mass * (J[0][i] * J[0][j] + J[1][i] * J[1][j])
            De[i][j] = acc
    Y = _solve(De, [[E[0][i], E[1][i]] for i in range(4)])  # D_e⁻¹ Eᵀ, 4×2
    S = [[sum((E[r][i] * Y[i][c] for i in range(1, 4)), E[r][0] * Y[0][c]) for c in range(2)]
         for r in range(2)]  # fmt: skip
    v = (E[0][0] * dq1 + E[0][1] * dq2, E[1][0] * dq1 + E[1][1] * dq2)  # E q̇_e⁻
    det = S[0][0] * S[1][1] - S[0][1] * S[1][0]
    F = ((S[0][1] * v[1] - S[1][1] * v[0]) / det, (S[1][0] * v[0] - S[0][0] * v[1]) / det)
    dqe = [dq1, dq2, zero, zero]
    dqp = [dqe[i] + Y[i][0] * F[0] + Y[i][1] * F[1] for i in range(4)]
    x_plus = (q1 + q2 - pi, 2 * pi - q2, dqp[0] + dqp[1], -dqp[1])
    return x_plus, F, (dqp[2], dqp[3])


def _singularity(geo_d: CL.FieldData, ops, q1, q2):
    """s(q) = (d11 r2 − d12 r1)/d11 (``coords.singularity``)."""
    c2 = ops.cos(q2)
    d11 = geo_d.t1 + geo_d.t2 + 2 * geo_d.t3 * c2
    d12 = geo_d.t2 + geo_d.t3 * c2
    c1, c12 = ops.cos(q1), ops.cos(q1 + q2)
    r1 = geo_d.g4 * c1 + geo_d.g5 * c12
    r2 = geo_d.g5 * c12
    return (d11 * r2 - d12 * r1) / d11


# --------------------------------------------------------------------------------------------
# Within the step and the touchdown


class _Ctx(NamedTuple):
    d: CL.FieldData  # interval constants of the field
    geo: _Geometry  # interval geometry
    step_min: iv.Interval
    half_pi: float  # a float below π/2
    n_cells: int
    t_max: float


def _field_span(ctx: _Ctx, x, t: iv.Interval):
    """The field over a time span that may cross cells of the gait's grid: the hull of each
    touched cell's field (its cubic ξ_ref evaluated over the whole span: a superset)."""
    hg = ctx.d.h_g
    lo = max(int(np.floor(float(t.lo) / hg)) - 1, 0)
    hi = min(int(np.floor(float(t.hi) / hg)) + 1, ctx.n_cells - 1)
    out = None
    for cell in range(lo, hi + 1):
        f = CL.field(iv.INTERVAL_OPS, ctx.d, x, t, cell)[0]
        out = f if out is None else tuple(iv.hull(a, b) for a, b in zip(out, f, strict=True))
    return out


def _flags_ok(ctx: _Ctx, B: iv.Interval) -> str:
    """'' when no flag can trip on the box B (|q1| < π/2, |s(q)| ≥ s_min), else which."""
    if not float(iv.mag(B[0])) < ctx.half_pi:
        return "|q1| may reach π/2 (fell)"
    try:
        s = _singularity(ctx.d, iv.INTERVAL_OPS, B[0], B[1])
    except InputError:
        return "d11 not bounded away from 0"
    if not (float(s.lo) >= S_MIN or float(s.hi) <= -S_MIN):
        return f"|s(q)| may fall below s_min (s ∈ [{float(s.lo):.3g}, {float(s.hi):.3g}])"
    return ""


def _guard_positive(ctx: _Ctx, B: iv.Interval) -> bool:
    """g = max(h, step_min − x_sw) > 0 on B."""
    h, _ = _height(iv.INTERVAL_OPS, ctx.geo, B[0], B[1])
    ahead = _ahead(iv.INTERVAL_OPS, ctx.geo, B[0], B[1])
    return bool(float(h.lo) > 0 or float((ctx.step_min - ahead).lo) > 0)


class DSet(NamedTuple):
    """The set {c + A (r + s) : ‖r‖₂ ≤ ρ₀, s ∈ S}: r the region's own coordinates r = A₀⁻¹e
    (never wrapped), S an Interval (4,) collecting everything else (the nonlinear part of the
    steps, the remainders, the rounding); c an Interval, A a float matrix."""

    c: iv.Interval
    A: np.ndarray
    S: iv.Interval
    rho0: float

    def as_set(self) -> flow.Set:
        """The same set as a flow.Set (r boxed into [−ρ₀, ρ₀]⁴)."""
        return flow.Set(c=self.c, A=self.A, R=self.S + iv.Interval(-self.rho0, self.rho0))


def dstep(fn, ds: DSet, t0: iv.Interval, h: iv.Interval, order: int, halvings: int = 0):
    """One validated step of a :class:`DSet` (the parallelepiped method with the region's
    coordinates kept apart): x(t0 + h) ∈ y + m (r + s), m = J A; the new frame A' = mid(m), and
    A'⁻¹(y + m(r + s) − c') = r + [(P̃m − I) r + P̃m s + P̃(y − c')] up to the ε-bound of A'⁻¹,
    so r passes unchanged and the bracket is the new S (docs/validated.md §6.1). Returns
    (DSet, B, first order used); halves the step where the a-priori enclosure fails."""
    parts = flow.step_parts(fn, ds.as_set(), t0, h, order)
    if parts is None:
        if halvings >= 8:
            raise flow.EnclosureError("no a-priori enclosure after 8 halvings of the step")
        half = 0.5 * h
        d1, b1, f1 = dstep(fn, ds, t0, half, order, halvings + 1)
        d2, b2, f2 = dstep(fn, d1, t0 + half, half, order, halvings + 1)
        return d2, iv.hull(b1, b2), f1 or f2
    y, dt, b, _, used = parts
    m = iv.matmul(dt, iv.point(ds.A))
    q = iv.midpoint(m)
    p, eps = flow.inverse_bound(q)
    if not eps < 0.5:
        raise flow.EnclosureError(f"the set's frame is singular (‖I − P̃A'‖ = {eps:.3g})")
    c_new = iv.point(iv.midpoint(y))
    pm = iv.matmul(iv.point(p), m)
    rb = iv.Interval(-ds.rho0, ds.rho0) * np.ones(4)
    extra = iv.matmul(pm - np.eye(4), rb) + iv.matmul(pm, ds.S) + iv.matmul(iv.point(p), y - c_new)
    pad = flow.inverse_pad(ds.rho0 + float(np.max(iv.mag(extra))), eps)
    return DSet(c=c_new, A=q, S=extra + iv.Interval(-pad, pad), rho0=ds.rho0), b, used == 1


class Window(NamedTuple):
    """The touchdown window: the set s at t_a (a flow.Set), the a-priori box B of every
    trajectory over span = [t_a, t_a + Δ], F = f(span, B), D = ∇h(B)·F (< 0), grad_x: ∇h over
    the hull of box(s) and its centre c, t_c: an Interval holding every touchdown time; ds:
    the set as a :class:`DSet` (None for a flow.Set)."""

    s: flow.Set
    t_a: iv.Interval
    span: iv.Interval
    B: iv.Interval
    F: iv.Interval
    D: iv.Interval
    grad_x: tuple
    t_c: iv.Interval
    ds: DSet | None = None


def _window(ctx: _Ctx, s: flow.Set, t_a: iv.Interval):
    """The touchdown window from the set s at t_a (docstring of the module, 2), or a reason."""
    X = flow.box(s)
    geo = ctx.geo
    H, _ = _height(iv.INTERVAL_OPS, geo, X[0], X[1])
    Xc = iv.hull(X, s.c)  # holds the segments from the centre c to every x_a (mean value)
    _, gx = _height(iv.INTERVAL_OPS, geo, Xc[0], Xc[1])
    if not float(H.lo) > 0:
        return "the foot may be at the ground already at the window's start"
    F0 = iv.stack(_field_span(ctx, tuple(X[i] for i in range(4)), t_a))
    D0 = gx[0] * F0[0] + gx[1] * F0[1]
    if not float(D0.hi) < 0:
        return "ḣ not negative at the window's start"
    delta = 2.0 * float(H.hi) / -float(D0.hi) + 1e-12
    span = iv.hull(t_a, t_a + delta)

    def fn(ops, x, t):
        return _field_span(ctx, x, t)

    B = flow.apriori(fn, X, span, delta)
    if B is None:
        return "no a-priori box over the touchdown window"
    F = iv.stack(_field_span(ctx, tuple(B[i] for i in range(4)), span))
    _, gb = _height(iv.INTERVAL_OPS, geo, B[0], B[1])
    D = gb[0] * F[0] + gb[1] * F[1]
    if not float(D.hi) < 0:
        return f"ḣ not bounded away from 0 on the window (ḣ ∈ [{D.lo:.3g}, {D.hi:.3g}])"
    ahead = _ahead(iv.INTERVAL_OPS, geo, B[0], B[1]) - ctx.step_min
    if not float(ahead.lo) > 0:
        return "x_sw − step_min not positive on the window (the step_min branch may be active)"
    flag = _flags_ok(ctx, B)
    if flag:
        return flag + " on the touchdown window"
    tau = H / (-D)
    if not float(tau.hi) <= delta:
        return "the crossing may come after the window"
    t_c = t_a + tau
    if not float(t_c.hi) < ctx.t_max:
        return "no touchdown before t_max · T"
    return Window(s=s, t_a=t_a, span=span, B=B, F=F, D=D, grad_x=gx, t_c=t_c)


class _Flow(NamedTuple):
    window: Window | None
    message: str
    steps: int
    first_order: int
    halvings: int


def touchdown(
    ctx: _Ctx,
    s,
    order: int = ORDER,
    levels: int = LEVELS,
    t0=0,
    frame: str = "parallelepiped",
) -> _Flow:
    """Carries the set s (a :class:`DSet`, or a flow.Set stepped by ``flow.step`` with
    ``frame``) from time t0 (a multiple of h_g/2^levels, as a Fraction of h_g) up to a
    touchdown window (module docstring, 1–2): cell-aligned validated steps, each checked
    for g > 0 and no flag on its a-priori box; a step on which g > 0 fails is halved (to
    h_g/2^levels), then the window is tried from its start."""
    d = ctx.d
    hg = iv.point(d.h_g)
    u, L, steps, n_first, halv = Fraction(t0), 0, 0, 0, 0
    while 2**L * u != int(2**L * u):
        L += 1

    def stop(message, win=None):
        return _Flow(window=win, message=message, steps=steps, first_order=n_first, halvings=halv)

    while True:
        cell = int(np.floor(u))
        if cell >= ctx.n_cells:
            return stop("no touchdown on the gait's grid (1.5 T)")
        hstep = Fraction(1, 2**L)
        t0i = hg * float(u)
        h = hg * float(hstep)

        def fn(ops, x, t, cell=cell):
            return CL.field(ops, d, x, t, cell)[0]

        try:
            if isinstance(s, DSet):
                s1, B, first = dstep(fn, s, t0i, h, order)
            else:
                s1, info = flow.step(fn, s, t0i, h, order, frame=frame)
                B, first = info.B, info.first_order
                halv += info.halvings
        except flow.EnclosureError as err:
            return stop(f"t = {float(u) * d.h_g:.6g}: {err}")
        steps += 1
        n_first += first
        flag = _flags_ok(ctx, B)
        if flag:
            return stop(f"t = {float(u) * d.h_g:.6g}: {flag}")
        if _guard_positive(ctx, B):
            s, u = s1, u + hstep
            continue
        if L < levels:
            L += 1
            continue
        win = _window(ctx, s.as_set() if isinstance(s, DSet) else s, t0i)
        if isinstance(win, str):
            return stop(f"t = {float(u) * d.h_g:.6g}: {win}")
        if isinstance(s, DSet):
            win = win._replace(ds=s)
        return stop("", win)


class Landing(NamedTuple):
    """The pre-impact and post-impact enclosures of a window: x_minus (Interval (4,)), x_plus
    (Interval (4,)), and the mean-value form e⁺ − y ∈ G R: y (Interval (4,)), G (Interval
    (4, 4)), R (the set's Interval (4,)); F_y and lift_y: Intervals over x_minus; for a
    :class:`DSet`, R = [−ρ₀, ρ₀]⁴ + S with r (‖r‖₂ ≤ ρ₀) and S kept apart."""

    x_minus: iv.Interval
    x_plus: iv.Interval
    y: iv.Interval
    G: iv.Interval
    R: iv.Interval
    F_y: iv.Interval
    lift_y: iv.Interval
    S: iv.Interval | None = None
    rho0: float | None = None


def _outer(a: iv.Interval, b: iv.Interval) -> iv.Interval:
    return iv.Interval(0.0, 0.0) + a[:, None] * b[None, :]


def land(ctx: _Ctx, win: Window, impact=impact_map) -> Landing:
    """The pre-impact state (module docstring, 2) and the impact (3) in mean-value form."""
    s = win.s
    c, A, R = s.c, s.A, s.R
    Hc, _ = _height(iv.INTERVAL_OPS, ctx.geo, c[0], c[1])
    coef = win.F / win.D
    z0 = c - coef * Hc
    grad = iv.stack([win.grad_x[0], win.grad_x[1], iv.point(0.0), iv.point(0.0)])
    Mg = iv.point(np.eye(4)) - _outer(coef, grad)
    M1 = iv.matmul(Mg, iv.point(A))
    Xm = z0 + iv.matmul(M1, R)
    Xm = iv.intersection(Xm, win.B)
    xh = iv.midpoint(z0)
    xp_hat = iv.stack(
        impact(iv.INTERVAL_OPS, ctx.geo, tuple(iv.point(xh)[i] for i in range(4)), _PI)[0]
    )
    duals = iv.Dual.variables(iv.hull(Xm, xh))  # holds the segments from x̂ to every x⁻
    xp_d, F_d, lift_d = impact(iv.DUAL_OPS, ctx.geo, tuple(duals), _PI)
    DD = iv.stack([v.grad for v in xp_d])  # DΔ over X⁻, (4, 4)
    x_plus = iv.stack([v.value for v in xp_d])
    y = xp_hat + iv.matmul(DD, z0 - xh)
    G = iv.matmul(DD, M1)
    return Landing(
        x_minus=Xm,
        x_plus=x_plus,
        y=y,
        G=G,
        R=R,
        F_y=F_d[1].value,
        lift_y=lift_d[1].value,
        S=None if win.ds is None else win.ds.S,
        rho0=None if win.ds is None else win.ds.rho0,
    )


# --------------------------------------------------------------------------------------------
# The region and the contraction


def _gershgorin(S: iv.Interval) -> tuple[float, float]:
    """(lower, upper) bounds of the eigenvalues of every symmetric matrix in S (Gershgorin)."""
    n = S.shape[0]
    off = [sum(float(iv.mag(S[i, j])) for j in range(n) if j != i) for i in range(n)]
    lo = min(float(S[i, i].lo) - off[i] for i in range(n))
    hi = max(float(S[i, i].hi) + off[i] for i in range(n))
    lo = float(np.nextafter(lo - 1e-15 * abs(lo), -np.inf))
    return lo, float(np.nextafter(hi + 1e-15 * abs(hi), np.inf))


class _Frame(NamedTuple):
    A0: np.ndarray
    Pinv: np.ndarray
    eps: float
    rho0: float
    rho1: float


def _frame(P: np.ndarray) -> _Frame | str:
    """A₀ = V Λ^{-1/2} (P = V Λ Vᵀ: orthogonal columns, the principal axes of R) with the
    checks that make x* + A₀[−ρ₀, ρ₀]⁴ hold R and eᵀPe ≤ ρ₁²‖A₀⁻¹e‖² (module docstring).
    Orthogonal columns matter: Lohner's QR re-orientation of a sheared start (L⁻ᵀ, P = LLᵀ)
    wraps it into a box far larger than the set (docs/validated.md §6)."""
    lam, vec = np.linalg.eigh(P)
    A0 = vec / np.sqrt(lam)[None, :]
    S = iv.matmul(iv.matmul(iv.point(A0.T), iv.point(P)), iv.point(A0))
    lo, hi = _gershgorin(S)
    rho0 = rho1 = 1.0 + PAD
    if not (lo * rho0**2 >= 1.0 and hi <= rho1**2):
        return f"A₀ᵀPA₀ is not I to within {PAD:g} (eigenvalues in [{lo:.12g}, {hi:.12g}])"
    Pinv, eps = flow.inverse_bound(A0, (vec * np.sqrt(lam)[None, :]).T)
    if not eps < 0.5:
        return "the region's frame is singular"
    return _Frame(A0=A0, Pinv=Pinv, eps=eps, rho0=rho0, rho1=rho1)


def _cholesky_pd(S: iv.Interval) -> bool:
    """Whether the interval Cholesky factorisation of S succeeds (every pivot > 0): then every
    symmetric matrix in S is positive definite."""
    n = S.shape[0]
    L = [[None] * n for _ in range(n)]
    for k in range(n):
        d = S[k, k]
        for j in range(k):
            d = d - L[k][j] * L[k][j]
        if not float(d.lo) > 0:
            return False
        L[k][k] = iv.sqrt(d)
        for i in range(k + 1, n):
            v = S[i, k]
            for j in range(k):
                v = v - L[i][j] * L[k][j]
            L[i][k] = v / L[k][k]
    return True


def _norm2(a: np.ndarray) -> iv.Interval:
    """An enclosure of the 2-norm of the float vector a (the Frobenius norm of a matrix)."""
    s = iv.dsum(iv.point(a) * iv.point(a), axis=0)
    return iv.sqrt(s if np.ndim(s.lo) == 0 else iv.dsum(s, axis=0))


def spectral_bound(M: iv.Interval) -> float:
    """σ ≥ ‖M‖₂ for every matrix in the interval matrix M: ‖mid‖₂ (a float estimate, 1e-9
    up, checked by the interval Cholesky of σ²I − midᵀmid; else its Frobenius norm) plus the
    Frobenius norm of the radius, rounded up."""
    mid, rad = iv.midpoint(M), iv.radius(M)
    sig = float(np.linalg.norm(mid, 2)) * (1 + 1e-9) + 1e-300
    mm = iv.matmul(iv.point(mid.T), iv.point(mid))
    if not _cholesky_pd(iv.point(sig**2 * np.eye(mid.shape[0])) - mm):
        sig = float(_norm2(mid).hi)
    return float((iv.point(sig) + float(_norm2(rad).hi)).hi)


def contraction(fr: _Frame, x_star: np.ndarray, ld: Landing) -> float:
    """λ ≥ √(eᵀPe) for every e⁺ = Δ(x⁻) − x* of the landing (module docstring, 4). With the
    region's coordinates r kept apart (a :class:`DSet`), w = P̃e = P̃(y − x*) + P̃G s + P̃G r
    is bounded by ‖mag of the first two‖₂ + ρ₀ σ(P̃G) (the ball, not its box), and
    ‖A₀⁻¹e‖₂ ≤ ‖w‖₂/(1 − ‖I − P̃A₀‖_F)."""
    Pi = iv.point(fr.Pinv)
    PG = iv.matmul(Pi, ld.G)
    if ld.S is None:
        u = iv.matmul(Pi, ld.y - x_star) + iv.matmul(PG, ld.R)
        pad = flow.inverse_pad(float(np.max(iv.mag(u))), fr.eps)
        return float((_norm2(iv.mag(u + iv.Interval(-pad, pad))) * fr.rho1).hi)
    u0 = iv.mag(iv.matmul(Pi, ld.y - x_star) + iv.matmul(PG, ld.S))
    norm = _norm2(u0) + ld.rho0 * spectral_bound(PG)
    fro = _norm2(iv.mag(iv.point(np.eye(4)) - iv.matmul(Pi, iv.point(fr.A0))))
    if not float(fro.hi) < 0.5:
        return float("inf")
    return float((norm / (1.0 - fro) * fr.rho1).hi)


def _context(g: Gait, K, u_max, step_min) -> _Ctx:
    d = CL.field_data(g, K, u_max, intervals=True)
    sm = float(default_step_min(g.walker, g.a)) if step_min is None else float(step_min)
    return _Ctx(
        d=d,
        geo=_geometry(g.walker, intervals=True),
        step_min=iv.point(sm),
        half_pi=float(np.nextafter(np.pi / 2, 0.0)),
        n_cells=CL.n_cells(d),
        t_max=T_MAX * float(g.T),
    )


class Attempt(NamedTuple):
    """What :func:`attempt` computed: the proof, the flow to the touchdown window (or None when
    the region's frame failed) and the landing (or None where it was not reached)."""

    proof: Proof
    flow: _Flow | None
    landing: Landing | None


def prove(g: Gait, K, u_max, P, **kw) -> Proof:
    """A proof that R = {eᵀPe ≤ 1} (e = x⁺ − x*, x* = g.x0) is invariant and contracting for
    the real step map at ±u_max: :func:`attempt`'s proof (the same keywords)."""
    return attempt(g, K, u_max, P, **kw).proof


def attempt(
    g: Gait,
    K,
    u_max,
    P,
    *,
    step_min=None,
    order: int = ORDER,
    levels: int = LEVELS,
    frame: str = FRAME,
    impact=impact_map,
) -> Proof:
    """A proof that R = {eᵀPe ≤ 1} (e = x⁺ − x*, x* = g.x0) is invariant and contracting for
    the real step map at ±u_max (module docstring; docs/validated.md §6).

    Args:
      g: the gait (x* = g.x0); K: gain (4,); u_max: torque limit [Nm]; P: (4, 4) positive
        definite; step_min: the guard's [m] (None: the gait's default); order: Taylor order;
        levels: halvings of a cell near the touchdown; impact: the impact map (a test plants a
        wrong one).
    Returns:
      :class:`Attempt` (its proof is :func:`prove`'s).
    """
    start = time.perf_counter()
    V.instance("g", g, Gait)
    P = np.asarray(P, dtype=np.float64)
    if P.shape != (4, 4) or not np.all(np.isfinite(P)) or not np.array_equal(P, P.T):
        raise InputError("P must be a finite symmetric 4×4 matrix")
    if not np.min(np.linalg.eigvalsh(P)) > 0:
        raise InputError("P must be positive definite (R = {eᵀPe ≤ 1} bounded)")
    u_max = V.number("u_max", u_max, positive=True)
    rd = _radius_delta(g, P)
    x_star = np.asarray(g.x0, dtype=np.float64)
    fl = ld = None

    def out(status, lam, message, t_c=(float("nan"), float("nan"))):
        pr = Proof(
            status=status,
            P=P,
            lam=lam,
            radius_delta=rd,
            n_boxes=1,
            seconds=time.perf_counter() - start,
            arithmetic=ARITHMETIC,
            assumptions=(),
            message=message,
            t_touchdown=t_c,
        )
        return Attempt(proof=pr, flow=fl, landing=ld)

    fr = _frame(P)
    if isinstance(fr, str):
        return out(Status.FAILED, np.inf, fr)
    ctx = _context(g, K, u_max, step_min)
    if frame == "doubleton":
        s0 = DSet(c=iv.point(x_star), A=fr.A0, S=iv.point(np.zeros(4)), rho0=fr.rho0)
    else:
        rb = iv.Interval(-fr.rho0, fr.rho0) * np.ones(4)
        s0 = flow.Set(c=iv.point(x_star), A=fr.A0, R=rb)
    fl = touchdown(ctx, s0, order, levels, frame=frame)
    if fl.window is None:
        return out(Status.FAILED, np.inf, fl.message)
    win = fl.window
    t_c = (float(win.t_c.lo), float(win.t_c.hi))
    try:
        ld = land(ctx, win, impact)
    except InputError as err:
        return out(Status.FAILED, np.inf, f"impact: {err}", t_c)
    if not (float(ld.F_y.lo) > 0 and float(ld.lift_y.lo) > 0):
        return out(Status.FAILED, np.inf, "the impulse or the lift-off may not be positive", t_c)
    lam = contraction(fr, x_star, ld)
    msg = (
        f"{fl.steps} validated steps ({fl.first_order} first order, {fl.halvings} halvings); "
        f"t_c ∈ [{t_c[0]:.9g}, {t_c[1]:.9g}]; x⁻ width {float(np.max(iv.width(ld.x_minus))):.3g}"
        f"; λ = {lam:.6g}"
    )
    return out(Status.PROVED if lam < 1.0 else Status.FAILED, lam, msg, t_c)


def first_order_metric(g: Gait, K, lam: float | None = None) -> tuple[np.ndarray, float]:
    """(P, ρ): the shape of a first-order Lyapunov region of the step map in post-impact state
    errors: M = Ξ Φ(T, 0) (``certify.step_transitions``, ``certify.impact_jacobian``, in
    ξ-errors), M_x = DT⁻¹ M DT (DT = ∂ξ/∂x at x*), P from the discrete Lyapunov equation
    (M_x/λ)ᵀ P (M_x/λ) − P + I = 0 (λ = min((1 + ρ)/2, ρ + 0.1) by default), scaled to unit
    largest eigenvalue; ρ = ρ(M). In x-errors with weight I the region is far rounder than
    ``cycle.state_metric`` of the ξ-error one (docs/validated.md §6: δ-radius / extent 0.10
    against 0.002), which is what the validated flow needs."""
    M = certify.impact_jacobian(g) @ certify.step_transitions(g, K)[-1]
    DT = np.asarray(poincare.xi_jacobian(g, g.x0))
    Mx = np.linalg.solve(DT, M @ DT)
    rho = float(np.max(np.abs(np.linalg.eigvals(M))))
    lam = min(0.5 * (1.0 + rho), rho + 0.1) if lam is None else float(lam)
    if not rho < lam < 1:
        raise InputError(f"need ρ(M) = {rho:.4g} < λ = {lam:.4g} < 1")
    Px = sla.solve_discrete_lyapunov((Mx / lam).T, np.eye(4))
    Px = 0.5 * (Px + Px.T)
    return Px / np.max(np.linalg.eigvalsh(Px)), rho


def region_of_radius(g: Gait, K, r: float) -> np.ndarray:
    """P of :func:`first_order_metric` scaled so that R's δ-box radius
    (``evidence.radius_delta``) is r (exactly symmetric)."""
    r = V.number("r", r, positive=True)
    P, _ = first_order_metric(g, K)
    P = P * (_radius_delta(g, P) / r) ** 2
    return 0.5 * (P + P.T)


def prove_radius(g: Gait, K, u_max, r: float, **kw) -> Proof:
    """:func:`prove` on :func:`region_of_radius` (g, K, r): the δ-radius 3e-6 is proved for the
    H2-box gain at ±10 Nm (λ = 0.905, docs/validated.md §6.3); one proof takes 1–2 min on an
    idle core."""
    return prove(g, K, u_max, region_of_radius(g, K, r), **kw)

"""The walker's closed-loop field within a step, written once for floats, intervals and interval
duals; docs/validated.md §2.

The same equations as ``walking.hybrid`` (``dynamics(w, x, controller_torque(g, K, x, t, u_max))``,
the RK4 walk):

    e = T(x) − ξ_ref(t),   w = w_ref(t) + K e,   τ = clip((w − β(x))/α(x), −u_max, u_max),
    D(q) q̈ + C(q, q̇) q̇ + G(q) = (0, τ),

with T(x) of ``coords.to_xi`` (p(q) on its continuous branch), α, β of ``coords.alpha_beta``, the
plant of ``model.dynamics``, ξ_ref(t) the gait's cubic Hermite interpolant
(``integrators.interpolate`` on the gait's grid) and w_ref(t) its polynomial. Here they are
functions of the arithmetic operators and of an :class:`~jaxacro.interval.Ops` namespace (sin,
cos, arctan, clip), so that one text evaluates on floats (``FLOAT_OPS``, to check it against
jaxacro's field), on intervals (``INTERVAL_OPS``: an enclosure of the field over a box) and on
interval duals (``DUAL_OPS``: the field and its Jacobian in (x, t) over a box). An enclosure of
a clipped value is the clipped enclosure; the dual's gradient of the clip encloses its Clarke
gradient (``interval.Dual.clip``).

The constants (θ of the walker, c and k of p(q)) are computed in the same kind of number from
the walker's parameters, which are exact float64 data like the gait's nodes and K; in intervals
their rounding is enclosed. ξ_ref is a different cubic on each cell [i h_g, (i + 1) h_g] of the
gait's grid: the caller names the cell (``cell``) whose closure holds t.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .. import interval as iv
from .. import validate as V
from ..errors import InputError
from .gait import Gait

__all__ = ["FieldData", "field_data", "field", "cell_of", "n_cells"]


class FieldData(NamedTuple):
    """The constants of the closed-loop field in one kind of number (floats or Intervals).

    t1, t2, t3: θ1, θ2, θ3; g4, g5: g θ4, g θ5; c, k: p(q)'s constants (paper (12));
    K: the gain (4 floats); u_max: the torque limit (float, or None for none); xi_poly: per cell
    the coefficients (a0, a1, a2, a3) of ξ_ref in powers of θ = t/h_g − cell, each (N, 4)
    (floats or an Interval); h_g: the gait's grid spacing (float);
    w_coeffs: w_ref's coefficients, ascending powers (floats).
    """

    t1: object
    t2: object
    t3: object
    g4: object
    g5: object
    c: object
    k: object
    K: tuple
    u_max: float | None
    xi_poly: tuple
    h_g: float
    w_coeffs: tuple


def field_data(g: Gait, K, u_max, *, intervals: bool) -> FieldData:
    """The constants of the field of gait g with gain K and limit u_max (None: no limit).

    intervals: False, floats (θ as ``Walker.to_theta``); True, Intervals enclosing the exact θ,
    c, k of the walker's float64 parameters.
    """
    V.instance("g", g, Gait)
    K = tuple(float(v) for v in V.vector("K", K, 4))
    u_max = V.number("u_max", u_max, positive=True, none=True)
    w = g.walker
    conv = iv.point if intervals else float
    conv_array = iv.point if intervals else np.asarray
    m, l_, b, ic, mh, gr = (conv(float(getattr(w, f))) for f in ("m", "l", "b", "I_c", "m_H", "g"))
    sqrt = iv.sqrt if intervals else np.sqrt
    a = l_ - b
    t1 = ic + m * a**2 + (mh + m) * l_**2
    t2 = ic + m * b**2
    t3 = m * l_ * b
    t4 = m * a + (mh + m) * l_
    t5 = m * b
    s = t1 + t2
    c = (t2 - t1) / sqrt(s**2 - 4 * t3**2)
    k = sqrt((s - 2 * t3) / (s + 2 * t3))
    h_g = float(g.t[1] - g.t[0])
    xi, dxi = np.asarray(g.xi, dtype=np.float64), np.asarray(g.dxi, dtype=np.float64)
    # the Hermite cubic y0 h00 + m0 h10 + y1 h01 + m1 h11 (m = h_g dy) in powers of θ
    y0, y1 = conv_array(xi[:-1]), conv_array(xi[1:])
    m0, m1 = h_g * conv_array(dxi[:-1]), h_g * conv_array(dxi[1:])
    xi_poly = (y0, m0, 3 * (y1 - y0) - 2 * m0 - m1, 2 * (y0 - y1) + m0 + m1)
    return FieldData(
        t1=t1,
        t2=t2,
        t3=t3,
        g4=gr * t4,
        g5=gr * t5,
        c=c,
        k=k,
        K=K,
        u_max=u_max,
        xi_poly=xi_poly,
        h_g=h_g,
        w_coeffs=tuple(float(v) for v in np.asarray(g.w_coeffs)),
    )


def n_cells(d: FieldData) -> int:
    """The number of cells of the gait's grid."""
    return d.xi_poly[0].shape[0]


def cell_of(d: FieldData, t: float) -> int:
    """The cell ``integrators.interpolate`` uses at float time t (clipped to the grid)."""
    return int(np.clip(np.floor(t / d.h_g), 0, n_cells(d) - 1))


def _xi_ref(d: FieldData, t, cell: int):
    """ξ_ref(t) on the cell, as 4 numbers: y0 + m0 θ + a2 θ² + a3 θ³ at θ = t/h_g − cell by
    Horner (``integrators.hermite`` written in powers of θ: the same cubic; over an interval of θ
    this form has a far smaller dependency effect than the Hermite basis)."""
    if not 0 <= cell < n_cells(d):
        raise InputError(f"cell {cell} is outside the gait's grid (0 … {n_cells(d) - 1})")
    th = t / d.h_g - cell
    a0, a1, a2, a3 = (a[cell] for a in d.xi_poly)
    return tuple(((a3[j] * th + a2[j]) * th + a1[j]) * th + a0[j] for j in range(4))


def _w_ref(d: FieldData, t):
    """w_ref(t) = Σ c_k t^k (Horner, as ``gait.w_ref``)."""
    acc = 0.0 * t
    for c in d.w_coeffs[::-1]:
        acc = acc * t + c
    return acc


def field(ops, d: FieldData, x, t, cell: int):
    """dx/dt of the walker's closed loop at state x and time t (docs/validated.md §2).

    Args:
      ops: an ``interval.Ops`` (FLOAT_OPS, INTERVAL_OPS or DUAL_OPS) matching the numbers.
      d: the constants (:func:`field_data`, floats or Intervals).
      x: (q1, q2, dq1, dq2), a sequence of 4 numbers (floats, Intervals or Duals).
      t: the time; cell: the gait cell whose closure holds t (:func:`cell_of` for floats).
    Returns:
      (dx, tau_u, tau): dx a tuple of 4 numbers, the unsaturated and the applied torque.
    """
    q1, q2, dq1, dq2 = x
    s2, c2 = ops.sin(q2), ops.cos(q2)
    d11 = d.t1 + d.t2 + 2 * d.t3 * c2
    d12 = d.t2 + d.t3 * c2
    d22 = d.t2
    det_d = d11 * d22 - d12 * d12
    s1, c1 = ops.sin(q1), ops.cos(q1)
    s12, c12 = ops.sin(q1 + q2), ops.cos(q1 + q2)
    r1 = d.g4 * c1 + d.g5 * c12
    r2 = d.g5 * c12
    # ξ = T(x), coords.to_xi (p(q) on its continuous branch, coords._f)
    branch = 0.5 * q2 + ops.arctan((d.k - 1) * s2 / ((1 + d.k) + (1 - d.k) * c2))
    xi = (
        q1 + 0.5 * q2 + d.c * branch,
        d11 * dq1 + d12 * dq2,
        d.g4 * s1 + d.g5 * s12,
        r1 * dq1 + r2 * dq2,
    )
    ref = _xi_ref(d, t, cell)
    w = _w_ref(d, t)
    for j in range(4):
        w = w + d.K[j] * (xi[j] - ref[j])
    # α, β: coords.alpha_beta
    alpha = (d11 * r2 - d12 * r1) / det_d
    h = d.t3 * s2
    f1 = h * (2 * dq1 * dq2 + dq2**2) + xi[2]
    f2 = -h * dq1**2 + d.g5 * s12
    a1 = (d22 * f1 - d12 * f2) / det_d
    a2 = (d11 * f2 - d12 * f1) / det_d
    w12 = dq1 + dq2
    beta = -d.g4 * s1 * dq1**2 - d.g5 * s12 * w12**2 + r1 * a1 + r2 * a2
    tau_u = (w - beta) / alpha
    tau = tau_u if d.u_max is None else ops.clip(tau_u, -d.u_max, d.u_max)
    # the plant: model.dynamics, D q̈ = (0, τ) − C q̇ − G
    g2 = f2 + tau
    ddq1 = (d22 * f1 - d12 * g2) / det_d
    ddq2 = (d11 * g2 - d12 * f1) / det_d
    return (dq1, dq2, ddq1, ddq2), tau_u, tau

"""Fixed-step integrators that take a vector field and know nothing about the controller.

The shape is trajax's ``integrators.rk4(dynamics, dt)``: a field ``f(x, t) -> dx/dt`` goes in, a
step ``(x, t) -> x(t + dt)`` comes out. States may be arrays or any pytree of arrays (the fused
rollout kernel uses 4-tuples of scalars so that everything stays elementwise under ``vmap``).

Steps with evaluation reuse (``rk4_fsal``, ``rk4_split``): the field is called as
``field(x, r)`` where r is the field's time input at the stage (for the tracking loop: the
reference ξ_ref, w_ref at the stage time, looked up once per call outside any ``vmap``), and
returns an *evaluation*, any object with an attribute ``dx`` (dx/dt, same pytree as x) and
whatever else the caller needs at the stage (the torque, s(q), ...). The evaluation at the end of
a step is the first of the next (first-same-as-last: 4 field evaluations a step). The tracking
rollout (``jaxacro.rollout``) and the hybrid walking rollout reuse these steps and add only
their guards (saturation switches, flags; impacts) and resets. ``erk_step`` / ``erk_split`` do
the same for any explicit Runge–Kutta ``Tableau`` (``RK4``, ``DOP853``): for a smooth field an
8th-order formula reaches a given accuracy with far fewer field evaluations than RK4.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = [
    "rk4",
    "rk4_step",
    "rk4_fsal",
    "rk4_split",
    "Tableau",
    "RK4",
    "DOPRI5",
    "TSIT5",
    "DOP853",
    "TABLEAUX",
    "erk_step",
    "erk_split",
    "linear_crossing",
    "hermite",
    "interpolate",
]


def _axpy(x, c, k):
    return jax.tree_util.tree_map(lambda a, b: a + c * b, x, k)


def rk4_step(field: Callable, x, t, dt, k1=None):
    """One classical RK4 step x(t) → x(t + dt) of dx/dt = field(x, t).

    Args:
      field: the vector field, ``field(x, t) -> dx`` (same pytree structure as x).
      x: the state at t (an array or a pytree of arrays).
      t, dt: the time and the step size (scalars; dt may be traced).
      k1: ``field(x, t)`` when the caller already has it (first-same-as-last reuse), else None.
    Returns:
      The state at t + dt.
    """
    k1 = field(x, t) if k1 is None else k1
    k2 = field(_axpy(x, 0.5 * dt, k1), t + 0.5 * dt)
    k3 = field(_axpy(x, 0.5 * dt, k2), t + 0.5 * dt)
    k4 = field(_axpy(x, dt, k3), t + dt)
    return jax.tree_util.tree_map(
        lambda xi, a, b, c, d: xi + (dt / 6) * (a + 2 * b + 2 * c + d), x, k1, k2, k3, k4
    )


def rk4(field: Callable, dt) -> Callable:
    """The RK4 step of ``field`` with step size dt, as a function ``(x, t) -> x(t + dt)``."""

    def step(x, t):
        return rk4_step(field, x, t, dt)

    return step


def rk4_fsal(field: Callable, x, ev1, dt, r_half, r_end):
    """One classical RK4 step of dx/dt = field(x, r).dx that reuses the evaluation at its start.

        k_i = field(x + dt a_i k_{i−1}, r(t + c_i dt)),  c = (0, ½, ½, 1),
        x(t + dt) = x + dt/6 (k1 + 2k2 + 2k3 + k4).

    Args:
      field: ``field(x, r) -> ev`` with ``ev.dx`` of x's structure (see the module docstring).
      x: the state at t; ev1: ``field(x, r(t))``.
      dt: step size (may be traced).
      r_half, r_end: the field's time input at t + dt/2 and at t + dt.
    Returns:
      (x(t + dt), (ev2, ev3, ev4, ev_new)): the new state, the evaluations at the three later
      stages and ``field(x(t + dt), r_end)`` (the first evaluation of the next step).
    """
    ev2 = field(_axpy(x, 0.5 * dt, ev1.dx), r_half)
    ev3 = field(_axpy(x, 0.5 * dt, ev2.dx), r_half)
    ev4 = field(_axpy(x, dt, ev3.dx), r_end)
    x_new = jax.tree_util.tree_map(
        lambda xi, a, b, c, d: xi + (dt / 6) * (a + 2 * b + 2 * c + d),
        x,
        ev1.dx,
        ev2.dx,
        ev3.dx,
        ev4.dx,
    )
    return x_new, (ev2, ev3, ev4, field(x_new, r_end))


def rk4_split(field: Callable, drive: Callable, x, ev1, t0, dt, frac):
    """The step [t0, t0 + dt] redone as two RK4 steps split at t0 + frac·dt (``rk4_fsal``).

    Used where the field is only piecewise smooth inside a step (a saturation switching, an
    impact guard): splitting at the located instant restores RK4's order on each piece.

    Args:
      field, x, ev1: as ``rk4_fsal`` (ev1 = field(x, drive(t0))).
      drive: ``drive(t) -> r``, the field's time input at any time t.
      t0, dt: the step; frac: the split fraction, 0 < frac < 1 (scalars, may be traced).
    Returns:
      (x(t0 + dt), stages): the evaluations at the 8 later stages, the last at x(t0 + dt).
    """
    dt1 = frac * dt
    dt2 = dt - dt1
    ta = t0 + dt1
    xa, sa = rk4_fsal(field, x, ev1, dt1, drive(t0 + 0.5 * dt1), drive(ta))
    xb, sb = rk4_fsal(field, xa, sa[-1], dt2, drive(ta + 0.5 * dt2), drive(t0 + dt))
    return xb, sa + sb


class Tableau(NamedTuple):
    """An explicit Runge–Kutta method of s stages (Butcher tableau):

        k_1 = f(x, t),  k_i = f(x + dt Σ_{j<i} a_ij k_j, t + c_i dt),  x(t + dt) ≈ x + dt Σ b_i k_i.

    a: rows 2…s of the strictly lower triangle (row i has i − 1 entries); b: the s weights;
    c: the s nodes (c_1 = 0); order: the classical order.
    """

    name: str
    order: int
    a: tuple
    b: tuple
    c: tuple

    @property
    def stages(self) -> int:
        """s, the field evaluations per step (with the end evaluation reused)."""
        return len(self.b)

    @property
    def inner_nodes(self) -> tuple:
        """The distinct nodes strictly inside (0, 1), sorted: the times at which a step needs the
        field's time input besides its two ends."""
        return tuple(sorted({c for c in self.c[1:] if 0.0 < c < 1.0}))


RK4 = Tableau(
    name="rk4",
    order=4,
    a=((0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)),
    b=(1 / 6, 1 / 3, 1 / 3, 1 / 6),
    c=(0.0, 0.5, 0.5, 1.0),
)

# Dormand & Prince's 8th-order method (Hairer, Nørsett & Wanner, Solving ODEs I, §II.10; the
# 12-stage formula of DOP853 without its error estimators): the float64 values of its coefficients.
DOP853 = Tableau(
    name="dop853",
    order=8,
    a=(
        (0.05260015195876773,),
        (0.0197250569845379, 0.0591751709536137),
        (0.02958758547680685, 0.0, 0.08876275643042054),
        (0.2413651341592667, 0.0, -0.8845494793282861, 0.924834003261792),
        (0.037037037037037035, 0.0, 0.0, 0.17082860872947386, 0.12546768756682242),
        (0.037109375, 0.0, 0.0, 0.17025221101954405, 0.06021653898045596, -0.017578125),
        (
            0.03709200011850479,
            0.0,
            0.0,
            0.17038392571223998,
            0.10726203044637328,
            -0.015319437748624402,
            0.008273789163814023,
        ),
        (
            0.6241109587160757,
            0.0,
            0.0,
            -3.3608926294469414,
            -0.868219346841726,
            27.59209969944671,
            20.154067550477894,
            -43.48988418106996,
        ),
        (
            0.47766253643826434,
            0.0,
            0.0,
            -2.4881146199716677,
            -0.590290826836843,
            21.230051448181193,
            15.279233632882423,
            -33.28821096898486,
            -0.020331201708508627,
        ),
        (
            -0.9371424300859873,
            0.0,
            0.0,
            5.186372428844064,
            1.0914373489967295,
            -8.149787010746927,
            -18.52006565999696,
            22.739487099350505,
            2.4936055526796523,
            -3.0467644718982196,
        ),
        (
            2.273310147516538,
            0.0,
            0.0,
            -10.53449546673725,
            -2.0008720582248625,
            -17.9589318631188,
            27.94888452941996,
            -2.8589982771350235,
            -8.87285693353063,
            12.360567175794303,
            0.6433927460157636,
        ),
    ),
    b=(
        0.054293734116568765,
        0.0,
        0.0,
        0.0,
        0.0,
        4.450312892752409,
        1.8915178993145003,
        -5.801203960010585,
        0.3111643669578199,
        -0.1521609496625161,
        0.20136540080403034,
        0.04471061572777259,
    ),
    c=(
        0.0,
        0.05260015195876773,
        0.0789002279381516,
        0.1183503419072274,
        0.2816496580927726,
        0.3333333333333333,
        0.25,
        0.3076923076923077,
        0.6512820512820513,
        0.6,
        0.8571428571428571,
        1.0,
    ),
)

# Dormand & Prince's 5th-order method (the solution weights of DOPRI5 / scipy's RK45, Hairer,
# Nørsett & Wanner, Solving ODEs I, §II.5): 6 stages, its 7th stage is the end evaluation.
DOPRI5 = Tableau(
    name="dopri5",
    order=5,
    a=(
        (1 / 5,),
        (3 / 40, 9 / 40),
        (44 / 45, -56 / 15, 32 / 9),
        (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
        (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
    ),
    b=(35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84),
    c=(0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0),
)

# Tsitouras' 5th-order method (Ch. Tsitouras, Comput. Math. Appl. 62 (2011) 770–775; the
# solution weights of Tsit5): 6 stages, the 7th is the end evaluation.
TSIT5 = Tableau(
    name="tsit5",
    order=5,
    a=(
        (0.161,),
        (-0.008480655492356989, 0.335480655492357),
        (2.8971530571054935, -6.359448489975075, 4.3622954328695815),
        (5.325864828439257, -11.748883564062828, 7.4955393428898365, -0.09249506636175525),
        (
            5.86145544294642,
            -12.92096931784711,
            8.159367898576159,
            -0.071584973281401,
            -0.028269050394068383,
        ),
    ),
    b=(
        0.09646076681806523,
        0.01,
        0.4798896504144996,
        1.379008574103742,
        -3.290069515436081,
        2.324710524099774,
    ),
    c=(0.0, 0.161, 0.327, 0.9, 0.9800255409045097, 1.0),
)

TABLEAUX = {t.name: t for t in (RK4, DOPRI5, TSIT5, DOP853)}


def combine(x, dt, coeffs, ks):
    """A Runge–Kutta stage or update x + dt Σ_j coeffs_j k_j over the nonzero coefficients
    (pytrees x and k_j alike; zero coefficients cost nothing): ``erk_step``'s and the hybrid
    rollout's dense output."""
    terms = [(c, k) for c, k in zip(coeffs, ks) if c != 0.0]

    def one(xi, *kv):
        acc = terms[0][0] * kv[0]
        for (c, _), kj in zip(terms[1:], kv[1:]):
            acc = acc + c * kj
        return xi + dt * acc

    return jax.tree_util.tree_map(one, x, *[k for _, k in terms])


def erk_step(tab: Tableau, field: Callable, x, ev1, dt, r_inner, r_end):
    """One step of the explicit Runge–Kutta method ``tab`` that reuses the evaluation at its
    start and returns the one at its end (the first of the next step), like ``rk4_fsal``.

    Args:
      tab: the ``Tableau``; field, x, ev1, dt: as ``rk4_fsal``.
      r_inner: the field's time inputs at t + c dt for c in ``tab.inner_nodes`` (a sequence).
      r_end: the time input at t + dt.
    Returns:
      (x(t + dt), evaluations at stages 2…s and at x(t + dt)): s evaluations.
    """
    at = dict(zip(tab.inner_nodes, r_inner))
    ks, evs = [ev1.dx], []
    for row, c in zip(tab.a, tab.c[1:]):
        ev = field(combine(x, dt, row, ks), r_end if c == 1.0 else at[c])
        ks.append(ev.dx)
        evs.append(ev)
    x_new = combine(x, dt, tab.b, ks)
    return x_new, tuple(evs) + (field(x_new, r_end),)


def erk_split(tab: Tableau, field: Callable, drive: Callable, x, ev1, t0, dt, frac):
    """``rk4_split`` for the method ``tab``: [t0, t0 + dt] as two steps split at t0 + frac·dt."""
    dt1 = frac * dt
    dt2 = dt - dt1
    ta = t0 + dt1
    xa, sa = erk_step(
        tab, field, x, ev1, dt1, [drive(t0 + c * dt1) for c in tab.inner_nodes], drive(ta)
    )
    inner_b = [drive(ta + c * dt2) for c in tab.inner_nodes]
    xb, sb = erk_step(tab, field, xa, sa[-1], dt2, inner_b, drive(t0 + dt))
    return xb, sa + sb


def linear_crossing(g0, g1):
    """The fraction θ at which the line through (0, g0) and (1, g1) crosses zero, g0 / (g0 − g1).

    Returns g0 (θ outside (0, 1): no crossing to use) when g0 = g1.
    """
    den = jax.numpy.where(g0 != g1, g0 - g1, 1.0)
    return g0 / den


def hermite(y0, dy0, y1, dy1, dt, theta):
    """Cubic Hermite interpolant on one step at the fraction theta ∈ [0, 1] of it.

    Args:
      y0, dy0: value and derivative at the start of the step; y1, dy1 at its end.
      dt: step length; theta: the fraction of the step (scalar or array broadcasting with y).
    Returns:
      y(t0 + theta·dt), exact for cubics (error O(dt⁴) for smooth y).
    """
    t2, t3 = theta * theta, theta * theta * theta
    h00 = 2 * t3 - 3 * t2 + 1
    h10 = t3 - 2 * t2 + theta
    h01 = -2 * t3 + 3 * t2
    h11 = t3 - t2
    return h00 * y0 + h10 * dt * dy0 + h01 * y1 + h11 * dt * dy1


def interpolate(y, dy, h, t_end, t):
    """Piecewise cubic Hermite interpolation of nodes on a uniform grid, at scalar t.

    Args:
      y, dy: values and derivatives at the nodes t_k = k h, shape (n + 1, ...).
      h: the grid spacing; t_end: the last node's time (t is clipped to [0, t_end]).
      t: the time (scalar, may be traced).
    Returns:
      y(t), shape y.shape[1:]: :func:`hermite` on the step that holds t.
    """
    n = y.shape[0] - 1
    t = jnp.clip(t, 0.0, t_end)
    i = jnp.clip(jnp.floor(t / h).astype(jnp.int32), 0, n - 1)
    return hermite(y[i], dy[i], y[i + 1], dy[i + 1], h, t / h - i)

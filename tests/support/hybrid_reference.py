"""An independent hybrid integrator for tests/lib/test_hybrid.py: scipy solve_ivp (DOP853) with
event location on the guard of SPEC §11, hand-derived walker dynamics
(tests/support/walker_physics.py), the conservation-law impact map, and the gait's reference
integrated alongside (z = (x, x_ref), the clock and x_ref(0) = g.x0 restarted at every impact);
and, on the same integration, how far a start is from a grazing landing (``guard_margins``,
``guard_clearance``: the gradient test's starts, docs/performance.md §5)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import minimize_scalar

from jaxacro import coords
from tests.support import walker_physics as wp


class _Setup(NamedTuple):
    """What every reference here builds from (g, K, u_max, step_min): the walker w, w_ref's
    coefficients c, K, the leg length l, step_min sm (None: the gait's default, one tenth of its
    step length), to_xi, the tracking field f of z = (x, x_ref), and the guard of SPEC §11 as a
    terminal downward event."""

    w: object
    c: np.ndarray
    K: np.ndarray
    l: float
    sm: float
    to_xi: object
    f: object
    guard: object


def _setup(g, K, u_max, step_min=None) -> _Setup:
    w, c = g.walker, np.asarray(g.w_coeffs)
    K = np.asarray(K, dtype=float)
    l = float(w.l)
    sm = 0.2 * l * np.sin(float(g.a)) if step_min is None else step_min
    to_xi = jax.jit(lambda x: coords.to_xi(w, x))

    def guard(t, z):
        return max(_branches(l, sm, z[:2]))

    guard.terminal, guard.direction = True, -1
    f = wp.tracking_field(w, c, K, to_xi, u_max)
    return _Setup(w=w, c=c, K=K, l=l, sm=sm, to_xi=to_xi, f=f, guard=guard)


def scipy_walk(g, K, x0, u_max, n_steps, step_min=None, rtol=1e-12, atol=1e-12):
    """Post-impact states (n+1, 4) and touchdown times (n,) of the walk from x0 (all steps must
    land). The controller tracks ξ_ref = T(x_ref) of the gait's reference ODE, integrated
    alongside on a clock restarted at every impact; τ = clip(τ_for_w(x, w_ref(t) + K e), ±u_max);
    touchdown is the first downward zero of max(h, step_min − x_sw) (terminal event)."""
    r = _setup(g, K, u_max, step_min)
    xs, tcs = [np.asarray(x0, dtype=float)], []
    for _ in range(n_steps):
        z0 = np.concatenate([xs[-1], np.asarray(g.x0)])
        sol = solve_ivp(
            r.f, (0.0, 1.5 * float(g.T)), z0, method="DOP853", rtol=rtol, atol=atol,
            events=r.guard,
        )  # fmt: skip
        if len(sol.t_events[0]) == 0:
            raise RuntimeError("no touchdown in the reference walk")
        tcs.append(sol.t_events[0][0])
        xs.append(wp.impact_conservation(r.w, sol.y_events[0][0][:4]))
    return np.array(xs), np.array(tcs)


def _branches(l, sm, q):
    """(h, step_min − x_sw) of SPEC §11 at q (arrays of q's trailing shape)."""
    return l * (np.cos(q[0]) + np.cos(q[0] + q[1])), sm - l * (np.sin(q[0]) + np.sin(q[0] + q[1]))


def _local_minima(l, sm, sol, t0, t1, n):
    """g = max(h, step_min − x_sw) at its interior local minima on [t0, t1] (sampled at n points,
    each refined by a bounded scalar search on the dense output: kinks included)."""
    ts = np.linspace(t0, t1, n)
    gs = np.max(_branches(l, sm, sol.sol(ts)[:2]), axis=0)
    idx = 1 + np.nonzero((gs[1:-1] < gs[:-2]) & (gs[1:-1] <= gs[2:]))[0]
    out = []
    for i in idx:
        r = minimize_scalar(
            lambda t: max(_branches(l, sm, sol.sol(t)[:2])),
            bounds=(ts[i - 1], ts[i + 1]),
            method="bounded",
            options={"xatol": 1e-12},
        )
        out.append(r.fun)
    return out


def guard_margins(g, K, x0, u_max, n_steps, step_min=None, rtol=1e-12, atol=1e-12, n=2000):
    """How far each step of the walk from x0 is from a grazing landing, where the touchdown
    jumps or kinks as the gain moves (the walk is not differentiable there): (n_steps,) [m],
    the smallest of, on the scipy trajectory (continued past t_c without the impact over about
    one grid step of the kernel, T/53):
      * g = max(h, step_min − x_sw) at its local minima before t_c (a near miss),
      * at t_c, the other branch's distance below 0 (a landing near the corner h = 0 =
        step_min − x_sw: the foot at the ground just as x_sw reaches step_min),
      * −min g after t_c (the depth of the landing: a shallow dip that a perturbation closes).
    """
    r = _setup(g, K, u_max, step_min)
    l, sm, f = r.l, r.sm, r.f
    kw = dict(method="DOP853", rtol=rtol, atol=atol, dense_output=True)
    x, out = np.asarray(x0, dtype=float), []
    after = float(g.T) / 53
    for _ in range(n_steps):
        z0 = np.concatenate([x, np.asarray(g.x0)])
        sol = solve_ivp(f, (0.0, 1.5 * float(g.T)), z0, events=r.guard, **kw)
        if len(sol.t_events[0]) == 0:
            raise RuntimeError("no touchdown in the reference walk")
        t_c, z_c = sol.t_events[0][0], sol.y_events[0][0]
        minima = _local_minima(l, sm, sol, 0.0, t_c, n)
        other = -min(_branches(l, sm, z_c[:2]))  # the branch that did not just cross 0
        cont = solve_ivp(f, (t_c, t_c + after), z_c, **kw)
        ts = np.linspace(t_c, t_c + after, n)
        depth = -np.min(np.max(_branches(l, sm, cont.sol(ts)[:2]), axis=0))
        out.append(min([other, depth, *minima]))
        x = wp.impact_conservation(r.w, z_c[:4])
    return np.array(out)


def guard_clearance(g, K, x0, u_max, tau_stop=1e6, rtol=1e-10, atol=1e-10, n=2000):
    """For a start that blows up in its first step: the smallest g = max(h, step_min − x_sw)
    [m] from t = 0 until the unsaturated hip torque reaches tau_stop (the walk is then past
    saving) or a touchdown (then ≤ 0): how far the swing foot stays from a landing before the
    walk fails."""
    r = _setup(g, K, u_max)

    def blown(t, z):
        e = np.asarray(r.to_xi(z[:4])) - np.asarray(r.to_xi(z[4:]))
        return tau_stop - abs(wp.tau_for_w(r.w, z[:4], wp.w_ref(r.c, t) + r.K @ e))

    blown.terminal = True
    z0 = np.concatenate([np.asarray(x0, dtype=float), np.asarray(g.x0)])
    sol = solve_ivp(
        r.f, (0.0, 1.5 * float(g.T)), z0, method="DOP853", rtol=rtol, atol=atol,
        events=[r.guard, blown], dense_output=True,
    )  # fmt: skip
    if len(sol.t_events[0]):
        return 0.0
    ts = np.linspace(0.0, sol.t[-1], n)
    return float(np.min(np.max(_branches(r.l, r.sm, sol.sol(ts)[:2]), axis=0)[1:]))

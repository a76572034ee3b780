"""An independent hybrid integrator for tests/lib/test_hybrid.py: scipy solve_ivp (DOP853) with
event location on the guard of SPEC §11, hand-derived walker dynamics
(tests/support/walker_physics.py), the conservation-law impact map, and the gait's reference
integrated alongside (z = (x, x_ref), the clock and x_ref(0) = g.x0 restarted at every impact)."""

from __future__ import annotations

import jax
import numpy as np
from scipy.integrate import solve_ivp

from jaxacro import coords
from tests.support import walker_physics as wp


def scipy_walk(g, K, x0, u_max, n_steps, step_min=None, rtol=1e-12, atol=1e-12):
    """Post-impact states (n+1, 4) and touchdown times (n,) of the walk from x0 (all steps must
    land). The controller tracks ξ_ref = T(x_ref) of the gait's reference ODE, integrated
    alongside on a clock restarted at every impact; τ = clip(τ_for_w(x, w_ref(t) + K e), ±u_max);
    touchdown is the first downward zero of max(h, step_min − x_sw) (terminal event)."""
    w, c = g.walker, np.asarray(g.w_coeffs)
    K = np.asarray(K, dtype=float)
    l = float(w.l)
    sm = 0.2 * l * np.sin(float(g.a)) if step_min is None else step_min
    f = wp.tracking_field(w, c, K, jax.jit(lambda x: coords.to_xi(w, x)), u_max)

    def guard(t, x):
        h = l * (np.cos(x[0]) + np.cos(x[0] + x[1]))
        return max(h, sm - l * (np.sin(x[0]) + np.sin(x[0] + x[1])))

    guard.terminal, guard.direction = True, -1
    xs, tcs = [np.asarray(x0, dtype=float)], []
    for _ in range(n_steps):
        z0 = np.concatenate([xs[-1], np.asarray(g.x0)])
        sol = solve_ivp(
            f, (0.0, 1.5 * float(g.T)), z0, method="DOP853", rtol=rtol, atol=atol, events=guard
        )
        if len(sol.t_events[0]) == 0:
            raise RuntimeError("no touchdown in the reference walk")
        tcs.append(sol.t_events[0][0])
        xs.append(wp.impact_conservation(w, sol.y_events[0][0][:4]))
    return np.array(xs), np.array(tcs)

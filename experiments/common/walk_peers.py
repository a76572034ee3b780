"""The walking peers of ``experiments.benchmark`` (no ``main``): the hybrid closed loop of
``jaxacro.walking`` integrated by the tools a user would pick (docs/walking.md §2, §3, §9).

The closed loop (SPEC §11), the same for every peer: within a step, on a clock that restarts at
every impact,

    e = T(x) − ξ_ref(t),   w = w_ref(t) + K e,   τ = sat_{u_max}((w − β(x))/α(x)),

ξ_ref(t) the cubic Hermite interpolant of the gait's grid (``gait.xi``, ``gait.dxi``, up to
1.5 T, clipped), w_ref(t) = Σ c_k t^k; touchdown is the first downward zero of the guard

    g(q) = max(h(q), step_min − x_sw(q)),   h = l (cos q1 + cos(q1 + q2)),
    x_sw = l (sin q1 + sin(q1 + q2)),

then the plastic impact (the 6×6 system of docs/walking.md §2) and the relabelling. A step
without touchdown before 1.5 T, a fall (|q1| ≥ π/2), a non-finite state or an invalid impact
(F_y ≤ 0, no lift-off) ends the trajectory (NaN from there on).

The peers:

* ``scipy_dop853``: ``scipy.integrate.solve_ivp`` (DOP853, rtol = atol), one step per call with
  the guard as a terminal event (direction −1: scipy locates it on the dense output with
  brentq), one trajectory at a time; the field, the guard and the impact map in plain Python
  scalars (``make_walk_kernels(identity)``: the source the numba peer compiles). With rtol 1e-12
  it is the reference every other walk is checked against.
* ``diffrax_tsit5_event``: ``diffrax.diffeqsolve`` (Tsit5, PID step-size control, rtol = atol)
  per step with ``diffrax.Event(g, root_finder=optimistix.Newton, direction=False)`` (the root of
  g on Tsit5's dense output), ``lax.scan`` over the steps, ``jax.vmap`` over the batch, ``jit``;
  the field is jaxacro's (``walking.controller_torque``, ``model.dynamics``) and the impact map
  ``impact.impact_full``, so the row measures diffrax's integrator and event handling.
* ``numba_rk4_hermite``: a numba (``njit``, libm trigonometry) loop over the trajectories and
  the steps: RK4 with ``n_per_step`` steps per T (the first stage of a step is the last field
  evaluation of the one before), the guard checked at every node, its root located on the RK4
  step's cubic Hermite interpolant by the Illinois method to 1e-15 m.

ξ_ref(t) and w_ref(t) of the scipy and numba peers are evaluated by this module's own code on the
gait's Hermite data (no precomputed table: the adaptive and located times are arbitrary).
"""

from __future__ import annotations

import math
import threading

import numpy as np

from jaxacro.errors import InputError, SolverError

WALK_PEER_NAMES = ("scipy_dop853", "diffrax_tsit5_event", "numba_rk4_hermite")
SCIPY_RTOL_LADDER = (1e-5, 3e-6, 1e-6, 3e-7, 1e-7, 3e-8, 1e-8, 3e-9, 1e-9, 3e-10, 1e-10, 1e-11)
DIFFRAX_TOL_LADDER = (1e-6, 3e-7, 1e-7, 3e-8, 1e-8, 3e-9, 1e-9, 3e-10, 1e-10, 3e-11, 1e-11)
NUMBA_STEP_LADDER = (64, 96, 128, 192, 256, 384, 512, 768)
T_MAX = 1.5  # touchdown must come before T_MAX · T (the gait's grid ends there)


def default_step_min(g) -> float:
    """step_min = 0.1 · 2 l sin a, a tenth of the gait's step length (SPEC §11)."""
    return 0.1 * 2.0 * float(g.walker.l) * math.sin(float(g.a))


class WalkData:
    """Plain-number data of the closed loop (gait, walker, K, u_max, step_min).

    Attributes:
      cs: (θ1, θ2, θ3, gθ4, gθ5, c, k, K1…K4, u_max (inf: none), l, step_min), floats.
      ws: (m, l, b, I_c, m_H) of the walker, floats (the impact map).
      xi, dxi: the gait's ξ grid and its derivative, (n + 1, 4) float arrays; hg: the spacing;
        t_end: the last node's time; wc: w_ref's coefficients (ascending), float array.
      T: the step duration.
    """

    def __init__(self, g, K, u_max: float | None = None, step_min: float | None = None):
        w = g.walker
        th = w.to_theta()
        t1, t2, t3 = float(th.theta1), float(th.theta2), float(th.theta3)
        s = t1 + t2
        c = (t2 - t1) / math.sqrt(s * s - 4 * t3**2)
        k = math.sqrt((s - 2 * t3) / (s + 2 * t3))
        K = np.asarray(K, dtype=float).reshape(4)
        u = math.inf if u_max is None else float(u_max)
        if not u > 0:
            raise InputError(f"u_max must be positive or None, got {u_max}")
        self.step_min = default_step_min(g) if step_min is None else float(step_min)
        if not (0 <= self.step_min < 2 * float(w.l) * math.sin(float(g.a))):
            raise InputError(
                f"step_min must be in [0, 2 l sin a) = [0, {2 * float(w.l) * math.sin(g.a):.4g}), "
                f"got {step_min}"
            )
        g4, g5 = float(th.g * th.theta4), float(th.g * th.theta5)
        self.cs = (t1, t2, t3, g4, g5, c, k, *map(float, K), u, float(w.l), self.step_min)
        self.ws = tuple(float(getattr(w, f)) for f in ("m", "l", "b", "I_c", "m_H"))
        self.xi = np.ascontiguousarray(np.asarray(g.xi, dtype=float))
        self.dxi = np.ascontiguousarray(np.asarray(g.dxi, dtype=float))
        t = np.asarray(g.t, dtype=float)
        self.hg, self.t_end = float(t[1] - t[0]), float(t[-1])
        self.wc = np.ascontiguousarray(np.asarray(g.w_coeffs, dtype=float))
        self.T = float(g.T)


def make_walk_kernels(jit):
    """The scalar closed-loop kernels of the walk, each wrapped by ``jit`` (``numba.njit`` or
    the identity, which gives the plain-Python functions of the scipy peer).

    Returns a dict: xi_ref, field, guard, impact, hermite, locate, walk_rk4.
    """

    @jit
    def xi_ref(t, xi, dxi, hg, t_end, m):
        """Component m of ξ_ref(t): cubic Hermite on the grid, t clipped to [0, t_end]."""
        n = xi.shape[0] - 1
        t = min(max(t, 0.0), t_end)
        i = min(max(int(math.floor(t / hg)), 0), n - 1)
        s = t / hg - i
        s2 = s * s
        s3 = s2 * s
        return (
            (2 * s3 - 3 * s2 + 1) * xi[i, m]
            + (s3 - 2 * s2 + s) * hg * dxi[i, m]
            + (-2 * s3 + 3 * s2) * xi[i + 1, m]
            + (s3 - s2) * hg * dxi[i + 1, m]
        )

    @jit
    def field(t, q1, q2, dq1, dq2, cs, xi, dxi, hg, t_end, wc):
        """dx/dt of the walker under the saturated tracking law (4 floats)."""
        t1, t2, t3, g4, g5, c, k, K0, K1, K2, K3, u_max = cs[:12]
        s1, c1 = math.sin(q1), math.cos(q1)
        s2, c2 = math.sin(q2), math.cos(q2)
        s12, c12 = math.sin(q1 + q2), math.cos(q1 + q2)
        d11 = t1 + t2 + 2.0 * t3 * c2
        d12 = t2 + t3 * c2
        det = d11 * t2 - d12 * d12
        r1 = g4 * c1 + g5 * c12
        r2 = g5 * c12
        xi3 = g4 * s1 + g5 * s12
        branch = 0.5 * q2 + math.atan((k - 1.0) * s2 / ((1.0 + k) + (1.0 - k) * c2))
        e0 = q1 + 0.5 * q2 + c * branch - xi_ref(t, xi, dxi, hg, t_end, 0)
        e1 = d11 * dq1 + d12 * dq2 - xi_ref(t, xi, dxi, hg, t_end, 1)
        e2 = xi3 - xi_ref(t, xi, dxi, hg, t_end, 2)
        e3 = r1 * dq1 + r2 * dq2 - xi_ref(t, xi, dxi, hg, t_end, 3)
        wr = 0.0
        for j in range(wc.shape[0] - 1, -1, -1):
            wr = wr * t + wc[j]
        alpha = (d11 * r2 - d12 * r1) / det
        hh = t3 * s2
        f1 = hh * (2.0 * dq1 * dq2 + dq2 * dq2) + xi3
        f2 = -hh * dq1 * dq1 + g5 * s12
        a1 = (t2 * f1 - d12 * f2) / det
        a2 = (d11 * f2 - d12 * f1) / det
        w12 = dq1 + dq2
        beta = -g4 * s1 * dq1 * dq1 - g5 * s12 * w12 * w12 + r1 * a1 + r2 * a2
        tau = (wr + K0 * e0 + K1 * e1 + K2 * e2 + K3 * e3 - beta) / alpha
        tau = min(max(tau, -u_max), u_max)
        return dq1, dq2, a1 - d12 / det * tau, a2 + d11 / det * tau

    @jit
    def guard(q1, q2, l, step_min):
        """g(q) = max(h(q), step_min − x_sw(q)) (SPEC §11)."""
        h = l * (math.cos(q1) + math.cos(q1 + q2))
        return max(h, step_min - l * (math.sin(q1) + math.sin(q1 + q2)))

    @jit
    def impact(q1, q2, dq1, dq2, ws):
        """The plastic impact and the relabelling: (q1⁺, q2⁺, dq1⁺, dq2⁺, F_y, lift-off ẏ_f).

        D_e (v⁺ − v⁻) = Eᵀ F, E v⁺ = 0 with E = [E_q, I]: v⁺ = P q̇⁺, P = [I; −E_q], so
        Pᵀ D_e P q̇⁺ = Pᵀ D_e v⁻ (2×2) and F = (D_e (v⁺ − v⁻))[2:] (docs/walking.md §2).
        """
        m, l, b, I_c, m_H = ws
        n1x, n1y = math.cos(q1), -math.sin(q1)
        n2x, n2y = math.cos(q1 + q2), -math.sin(q1 + q2)
        # ∂(point)/∂q of the stance COM, the hip, the swing COM, the swing foot: u n1 + v n2
        # for q1, v n2 for q2 (rows x, y); ∂/∂(x_f, y_f) = I for every point
        us = (l - b, l, l)
        vs = (0.0, 0.0, b)
        ms = (m, m_H, m)
        De = np.zeros((4, 4))
        Jx = np.zeros(4)
        Jy = np.zeros(4)
        for i in range(3):
            Jx[0], Jx[1], Jx[2], Jx[3] = us[i] * n1x + vs[i] * n2x, vs[i] * n2x, 1.0, 0.0
            Jy[0], Jy[1], Jy[2], Jy[3] = us[i] * n1y + vs[i] * n2y, vs[i] * n2y, 0.0, 1.0
            for r in range(4):
                for s in range(4):
                    De[r, s] += ms[i] * (Jx[r] * Jx[s] + Jy[r] * Jy[s])
        De[0, 0] += 2.0 * I_c  # the leg angles q1 and q1 + q2
        De[0, 1] += I_c
        De[1, 0] += I_c
        De[1, 1] += I_c
        P = np.zeros((4, 2))
        P[0, 0], P[1, 1] = 1.0, 1.0
        P[2, 0], P[3, 0] = -(l * n1x + l * n2x), -(l * n1y + l * n2y)
        P[2, 1], P[3, 1] = -l * n2x, -l * n2y
        vm = np.zeros(4)
        vm[0], vm[1] = dq1, dq2
        DP = np.zeros((4, 2))  # D_e P
        for r in range(4):
            for c in range(2):
                for s in range(4):
                    DP[r, c] += De[r, s] * P[s, c]
        M = np.zeros((2, 2))  # Pᵀ D_e P
        rv = np.zeros(2)  # Pᵀ D_e v⁻ = (D_e P)ᵀ v⁻
        for c in range(2):
            for r in range(4):
                rv[c] += DP[r, c] * vm[r]
                for c2 in range(2):
                    M[c, c2] += P[r, c] * DP[r, c2]
        det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
        p1 = (M[1, 1] * rv[0] - M[0, 1] * rv[1]) / det
        p2 = (M[0, 0] * rv[1] - M[1, 0] * rv[0]) / det
        vp = np.zeros(4)
        for r in range(4):
            vp[r] = P[r, 0] * p1 + P[r, 1] * p2
        F = np.zeros(4)
        for r in range(4):
            for s in range(4):
                F[r] += De[r, s] * (vp[s] - vm[s])
        return q1 + q2 - math.pi, 2.0 * math.pi - q2, p1 + p2, -p2, F[3], vp[3]

    @jit
    def hermite(y0, f0, y1, f1, h, s):
        s2 = s * s
        s3 = s2 * s
        return (
            (2 * s3 - 3 * s2 + 1) * y0
            + (s3 - 2 * s2 + s) * h * f0
            + (-2 * s3 + 3 * s2) * y1
            + (s3 - s2) * h * f1
        )

    @jit
    def locate(x, f, y, fy, h, g0, g1, l, step_min):
        """The guard's root s ∈ (0, 1] on the Hermite interpolant of one step (Illinois)."""
        sa, ga, sb, gb = 0.0, g0, 1.0, g1
        side = 0
        for _ in range(100):
            s = (sa * gb - sb * ga) / (gb - ga)
            q1 = hermite(x[0], f[0], y[0], fy[0], h, s)
            q2 = hermite(x[1], f[1], y[1], fy[1], h, s)
            gs = guard(q1, q2, l, step_min)
            if gs > 0:
                sa, ga = s, gs
                if side == 1:
                    gb *= 0.5
                side = 1
            else:
                sb, gb = s, gs
                if side == -1:
                    ga *= 0.5
                side = -1
            if abs(gs) < 1e-15 or sb - sa < 1e-15:
                break
        return sb

    @jit
    def walk_rk4(x0s, n_steps, n_per_step, cs, ws, xi, dxi, hg, t_end, wc, T):
        """RK4 walk of every start: (x_plus (B, N+1, 4), t_touchdown (B, N), evals (B,))."""
        B = x0s.shape[0]
        l, step_min = cs[12], cs[13]
        h = T / n_per_step
        n_total = int(round(T_MAX * n_per_step))
        xp = np.full((B, n_steps + 1, 4), np.nan)
        tc = np.full((B, n_steps), np.nan)
        evals = np.zeros(B)
        x = np.empty(4)
        y = np.empty(4)
        f = np.empty(4)
        fy = np.empty(4)
        for b in range(B):
            for j in range(4):
                xp[b, 0, j] = x0s[b, j]
            for n in range(n_steps):
                for j in range(4):
                    x[j] = xp[b, n, j]
                f[0], f[1], f[2], f[3] = field(
                    0.0, x[0], x[1], x[2], x[3], cs, xi, dxi, hg, t_end, wc
                )
                g0 = guard(x[0], x[1], l, step_min)
                ev = 1
                t_hit = -1.0
                for k in range(n_total):
                    t = k * h
                    a0, a1, a2, a3 = f[0], f[1], f[2], f[3]
                    hh = 0.5 * h
                    b0, b1, b2, b3 = field(
                        t + hh,
                        x[0] + hh * a0,
                        x[1] + hh * a1,
                        x[2] + hh * a2,
                        x[3] + hh * a3,
                        cs,
                        xi,
                        dxi,
                        hg,
                        t_end,
                        wc,
                    )
                    c0, c1, c2, c3 = field(
                        t + hh,
                        x[0] + hh * b0,
                        x[1] + hh * b1,
                        x[2] + hh * b2,
                        x[3] + hh * b3,
                        cs,
                        xi,
                        dxi,
                        hg,
                        t_end,
                        wc,
                    )
                    d0, d1, d2, d3 = field(
                        t + h,
                        x[0] + h * c0,
                        x[1] + h * c1,
                        x[2] + h * c2,
                        x[3] + h * c3,
                        cs,
                        xi,
                        dxi,
                        hg,
                        t_end,
                        wc,
                    )
                    w6 = h / 6.0
                    y[0] = x[0] + w6 * (a0 + 2.0 * (b0 + c0) + d0)
                    y[1] = x[1] + w6 * (a1 + 2.0 * (b1 + c1) + d1)
                    y[2] = x[2] + w6 * (a2 + 2.0 * (b2 + c2) + d2)
                    y[3] = x[3] + w6 * (a3 + 2.0 * (b3 + c3) + d3)
                    fy[0], fy[1], fy[2], fy[3] = field(
                        t + h, y[0], y[1], y[2], y[3], cs, xi, dxi, hg, t_end, wc
                    )
                    ev += 4
                    if not (
                        math.isfinite(y[0] + y[1] + y[2] + y[3] + fy[2] + fy[3])
                        and abs(y[0]) < 0.5 * math.pi
                    ):
                        break
                    g1 = guard(y[0], y[1], l, step_min)
                    if g0 > 0 and g1 <= 0:
                        s = locate(x, f, y, fy, h, g0, g1, l, step_min)
                        for j in range(4):
                            x[j] = hermite(x[j], f[j], y[j], fy[j], h, s)
                        t_hit = t + s * h
                        break
                    for j in range(4):
                        x[j] = y[j]
                        f[j] = fy[j]
                    g0 = g1
                evals[b] += ev
                if t_hit < 0:
                    break
                p0, p1, p2, p3, Fy, lift = impact(x[0], x[1], x[2], x[3], ws)
                if not (Fy > 0 and lift > 0):
                    break
                xp[b, n + 1, 0], xp[b, n + 1, 1], xp[b, n + 1, 2], xp[b, n + 1, 3] = p0, p1, p2, p3
                tc[b, n] = t_hit
        return xp, tc, evals

    return dict(
        xi_ref=xi_ref,
        field=field,
        guard=guard,
        impact=impact,
        hermite=hermite,
        locate=locate,
        walk_rk4=walk_rk4,
    )


_PY = None


def python_kernels() -> dict:
    """``make_walk_kernels`` as plain Python (the scipy peer's field, guard and impact map)."""
    global _PY
    if _PY is None:
        _PY = make_walk_kernels(lambda f: f)
    return _PY


_NUMBA = None
_LOCK = threading.Lock()


def numba_kernels() -> dict:
    """``make_walk_kernels`` compiled by numba (fastmath off, error_model "numpy"), compiled
    once per process (eagerly: the first call returns them ready)."""
    global _NUMBA
    with _LOCK:
        if _NUMBA is None:
            import numba

            opts = dict(fastmath=False, error_model="numpy")
            k = make_walk_kernels(numba.njit(**opts))
            x = np.array([[-0.2, math.pi + 0.4, 1.0, -1.0]])
            xi = np.zeros((3, 4))
            cs = (2.0, 1.0, 0.5, 1.0, 1.0, 0.1, 0.9, 0.0, 0.0, 0.0, 0.0, math.inf, 0.25, 0.01)
            k["walk_rk4"](
                x, 1, 2, cs, (1.0, 0.25, 0.1, 0.01, 3.0), xi, xi, 0.5, 1.0, np.zeros(1), 0.5
            )
            _NUMBA = k
    return _NUMBA


# --------------------------------------------------------------------------------------------
# scipy: solve_ivp with the guard as a terminal event, one trajectory at a time


def scipy_walk(d: WalkData, x0, n_steps: int, rtol: float, method: str = "DOP853"):
    """One walk by ``solve_ivp`` (rtol = atol) with event location, one call per step.

    Returns:
      (x_plus (N+1, 4), t_touchdown (N,), nfev (int)); NaN after a failure.
    """
    from scipy.integrate import solve_ivp

    k = python_kernels()
    cs, ws, xi, dxi, hg, te, wc = d.cs, d.ws, d.xi, d.dxi, d.hg, d.t_end, d.wc
    l, sm = cs[12], cs[13]

    def f(t, x):
        return np.array(k["field"](t, x[0], x[1], x[2], x[3], cs, xi, dxi, hg, te, wc))

    def ev(t, x):
        return k["guard"](x[0], x[1], l, sm)

    ev.terminal, ev.direction = True, -1
    xp = np.full((n_steps + 1, 4), np.nan)
    tc = np.full(n_steps, np.nan)
    xp[0] = np.asarray(x0, dtype=float)
    nfev = 0
    for n in range(n_steps):
        sol = solve_ivp(
            f, (0.0, T_MAX * d.T), xp[n], method=method, rtol=rtol, atol=rtol, events=ev
        )
        nfev += sol.nfev
        if sol.status != 1 or abs(sol.y_events[0][0][0]) >= 0.5 * math.pi:
            break
        x = sol.y_events[0][0]
        p0, p1, p2, p3, Fy, lift = k["impact"](x[0], x[1], x[2], x[3], ws)
        if not (Fy > 0 and lift > 0):
            break
        xp[n + 1] = (p0, p1, p2, p3)
        tc[n] = sol.t_events[0][0]
    return xp, tc, nfev


def scipy_walks(d: WalkData, x0s, n_steps: int, rtol: float):
    """``scipy_walk`` of every start: (x_plus (B, N+1, 4), t_touchdown (B, N), mean nfev)."""
    out = [scipy_walk(d, x0, n_steps, rtol) for x0 in np.asarray(x0s, dtype=float)]
    return (
        np.stack([o[0] for o in out]),
        np.stack([o[1] for o in out]),
        float(np.mean([o[2] for o in out])),
    )


def guards_agree(d: WalkData, x_plus, t_touchdown, margin: float = 1e-4) -> bool:
    """Whether the old guard (first downward sign change of h after x_sw > 0) and the SPEC guard
    give the same touchdowns on a walk (its post-impact states and touchdown times).

    At the foot-passing point x_sw = 0 the swing foot is at ground level by geometry (q2 = π),
    so the two differ only when, on some step, h changes sign downwards while
    0 < x_sw < step_min (the old guard lands there, the new one does not) or h ≤ 0 when x_sw
    reaches step_min (the new guard lands there). Checked on a DOP853 (rtol 1e-10) dense output
    at 2000 points per step, with h > margin required at x_sw = step_min.
    """
    from scipy.integrate import solve_ivp

    k = python_kernels()
    cs, xi, dxi, hg, te, wc = d.cs, d.xi, d.dxi, d.hg, d.t_end, d.wc
    l, sm = cs[12], cs[13]

    def f(t, x):
        return np.array(k["field"](t, x[0], x[1], x[2], x[3], cs, xi, dxi, hg, te, wc))

    for n in range(t_touchdown.shape[0]):
        if not np.isfinite(t_touchdown[n]):
            return False
        sol = solve_ivp(
            f,
            (0.0, t_touchdown[n]),
            x_plus[n],
            method="DOP853",
            rtol=1e-10,
            atol=1e-10,
            dense_output=True,
        )
        q = sol.sol(np.linspace(0.0, t_touchdown[n], 2000))[:2]
        h = l * (np.cos(q[0]) + np.cos(q[0] + q[1]))
        xsw = l * (np.sin(q[0]) + np.sin(q[0] + q[1]))
        hw = h[(xsw > 0) & (xsw < sm)]
        if np.any((hw[:-1] > 0) & (hw[1:] <= 0)):
            return False
        past = np.flatnonzero(xsw >= sm)
        if past.size == 0 or h[past[0]] <= margin:
            return False
    return True


# --------------------------------------------------------------------------------------------
# diffrax: diffeqsolve with diffrax.Event per step


def diffrax_walker(g, K, n_steps: int, step_min: float, max_steps: int = 4096):
    """A jitted (x0s (B, 4), tol, u_max) → (x_plus (B, N+1, 4), t_touchdown (B, N), steps (B,)).

    u_max: the torque limit (inf: none). Tsit5 with a PID controller (rtol = atol = tol; tol and
    u_max are traced: one program for a ladder and both levels), per step
    ``diffeqsolve`` from the clock 0 to 1.5 T with ``diffrax.Event`` on g(q) (downward, root by
    ``optimistix.Newton`` to 1e-13), then ``impact.impact_full``; NaN after a failure.
    """
    import diffrax
    import jax
    import jax.numpy as jnp
    import optimistix as optx

    from jaxacro import walking as Wk
    from jaxacro.model import dynamics
    from jaxacro.walking import impact as I

    w = g.walker
    Kj = jnp.asarray(K, dtype=jnp.float64)
    l, sm = float(w.l), float(step_min)

    def vf(t, y, args):
        return dynamics(w, y, Wk.controller_torque(g, Kj, y, t, args))

    def cond(t, y, args, **kwargs):
        h = l * (jnp.cos(y[0]) + jnp.cos(y[0] + y[1]))
        return jnp.maximum(h, sm - l * (jnp.sin(y[0]) + jnp.sin(y[0] + y[1])))

    term = diffrax.ODETerm(vf)
    solver = diffrax.Tsit5()
    event = diffrax.Event(cond, root_finder=optx.Newton(rtol=1e-13, atol=1e-13), direction=False)
    t_end = T_MAX * float(g.T)

    def one(x0, tol, u):
        def step(c, _):
            x, alive = c
            sol = diffrax.diffeqsolve(
                term,
                solver,
                0.0,
                t_end,
                None,
                x,
                args=u,
                stepsize_controller=diffrax.PIDController(rtol=tol, atol=tol),
                event=event,
                saveat=diffrax.SaveAt(t1=True),
                max_steps=max_steps,
                throw=False,
            )
            hit = sol.event_mask & (sol.result == diffrax.RESULTS.event_occurred)
            xm = sol.ys[-1]
            r = I.impact_full(w, xm)
            ok = alive & hit & (r.impulse[1] > 0) & (r.lift_off[1] > 0)
            ok = ok & (jnp.abs(xm[0]) < jnp.pi / 2) & jnp.all(jnp.isfinite(r.x_plus))
            xn = jnp.where(ok, r.x_plus, jnp.nan)
            return (jnp.where(ok, r.x_plus, x), ok), (
                xn,
                jnp.where(ok, sol.ts[-1], jnp.nan),
                sol.stats["num_steps"],
            )

        _, (xs, ts, ns) = jax.lax.scan(step, (x0, jnp.array(True)), None, length=n_steps)
        return jnp.concatenate([x0[None], xs]), ts, jnp.sum(ns)

    return jax.jit(jax.vmap(one, in_axes=(0, None, None)))


# --------------------------------------------------------------------------------------------
# errors


def walk_errors(x_plus, t_touchdown, ref_x_plus, ref_t) -> tuple[float, float]:
    """(max |Δt_touchdown|, max |Δx⁺|) against a reference walk; inf where either side failed
    and the other did not (both failing at the same step count as agreeing)."""
    x, r = np.asarray(x_plus), np.asarray(ref_x_plus)
    t, rt = np.asarray(t_touchdown), np.asarray(ref_t)
    if np.any(np.isnan(x) != np.isnan(r)) or np.any(np.isnan(t) != np.isnan(rt)):
        return math.inf, math.inf
    ok_x, ok_t = ~np.isnan(r), ~np.isnan(rt)
    dt = float(np.max(np.abs(t - rt)[ok_t], initial=0.0))
    dx = float(np.max(np.abs(x - r)[ok_x], initial=0.0))
    return dt, dx


def require_agreement(name: str, got, ours, tol_t: float, tol_x: float) -> tuple[float, float]:
    """(Δt, Δx) of a peer's walk against ours; SolverError when beyond (tol_t, tol_x)."""
    dt, dx = walk_errors(*got, *ours)
    if not (dt <= tol_t and dx <= tol_x):
        raise SolverError(
            f"walking peer {name} disagrees with jaxacro's walk: touchdown times by {dt:.3g} s "
            f"(allowed {tol_t:.3g}), post-impact states by {dx:.3g} (allowed {tol_x:.3g})"
        )
    return dt, dx

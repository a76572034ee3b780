"""The walking rows of ``experiments.benchmark`` beyond the throughput table: jaxacro's walk
against the walking peers (``experiments.common.walk_peers``) at matched accuracy, its accuracy
against scipy DOP853 (rtol 1e-12) with event location, and the reverse-mode gradient's cost.

Conventions (docs/walking.md §9; SPEC §11):
  accuracy starts: x0 = (q*, dq*·(1 + δ)) for δ in ACC_DELTAS (nominal and perturbed), walked
    ACC_STEPS steps unsaturated and at ±U_MAX; an error is the max over starts, steps and both
    levels of |Δ touchdown time| [s] and max-abs |Δ post-impact state|, against the reference
    (``scipy_dop853`` at rtol = atol = 1e-12, the SPEC guard with step_min = 0.1 · 2 l sin a).
  matched accuracy: each peer's setting is the cheapest on its ladder whose errors are at most
    TARGET_T and TARGET_X (else its last rung, reported as it is).
  agreement: every peer's walk on the accuracy starts must agree with jaxacro's to the sum of
    both errors against the reference (the triangle inequality, times 1.5), else SolverError.
  timing: ACC_STEPS steps from the accuracy starts and Monte-Carlo starts (δ uniform in ±20%,
    the seed) that walk all the steps, unsaturated, every contender on one pinned core, best
    of ``repeats``, interleaved; trajectory-steps = trajectories × ACC_STEPS. scipy is timed
    on a few of them only, diffrax on the first ``batch_diffrax``.
  gradient_over_forward: the time of ``jax.grad`` (reverse mode) of a walking loss w.r.t. K
    through ``jaxacro_walk`` over the first ``batch_grad`` timing starts, over the time of the
    forward walk of the same batch.

The jaxacro walk that is benchmarked is :func:`jaxacro_walk`, the one place to change when the
walking kernel changes.
"""

from __future__ import annotations

import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments.common import peers as pe
from experiments.common import walk_peers as wp
from jaxacro import walking as Wk
from jaxacro.errors import SolverError
from jaxacro.walking import sweep as SW

ACC_DELTAS = ((0.0, 0.0), (0.05, -0.03), (-0.1, 0.1))
ACC_STEPS = 10
U_MAX = 10.0  # Nm
TARGET_T = 1e-7  # s
TARGET_X = 1e-6
REF_RTOL = 1e-12
N_PER_STEP = 128  # the RK4 walk's steps per T (experiments.common.walk's FULL["n_per_step"])
# jaxacro's walk: "rk4" for now. With "dop853" (the kernel, docs/performance.md §5) the timing
# starts are chosen by the kernel's walk, and a landing it still misses (a guard dip shorter than
# its 32 samples, 1 of 512 Monte-Carlo starts) makes the RK4 peers refuse them (SolverError)
METHOD = "rk4"
SIZES = {
    "quick": {"batch": 256, "batch_diffrax": 32, "batch_grad": 32, "n_scipy": 2, "repeats": 2},
    "full": {"batch": 256, "batch_diffrax": 256, "batch_grad": 256, "n_scipy": 8, "repeats": 3},
}
for _s in SIZES.values():
    _s["n_steps"] = ACC_STEPS


# --------------------------------------------------------------------------------------------
# THE jaxacro walk that is benchmarked: swap the new kernel in here (and only here).


def jaxacro_walk(g, K, x0s, u_max, n_steps: int):
    """jaxacro's batched walk: (x_plus (B, N+1, 4), t_touchdown (B, N)) as JAX arrays, NaN
    after a failure (the peers' convention); ``walking.walk_batch`` with ``method=METHOD`` ("rk4":
    T/N_PER_STEP RK4 steps; "dop853": the DOP853 kernel on its 80-step grid).

    u_max: a float (``math.inf`` for none, passed to the walk as None).
    """
    cfg = Wk.WalkConfig(n_per_step=N_PER_STEP, max_steps=n_steps, method=METHOD)
    r = Wk.walk_batch(g, K, x0s, None if math.isinf(u_max) else float(u_max), cfg)
    done = r.completed
    x_plus = r.x_plus.at[:, 1:].set(jnp.where(done[..., None], r.x_plus[:, 1:], jnp.nan))
    return x_plus, jnp.where(done, r.t_touchdown, jnp.nan)


def walk_loss(g, K, x0s, n_steps: int):
    """mean_b ‖x⁺_N − x_ref(0)‖² over the trajectories that walk N steps (the others count 0;
    masked before the square, so a failure sends no NaN into the gradient by itself)."""
    x_plus, _ = jaxacro_walk(g, K, x0s, math.inf, n_steps)
    last = x_plus[:, -1]
    ok = jnp.all(jnp.isfinite(last), axis=-1)
    e = jnp.where(ok[:, None], last - g.x0[None], 0.0)
    return jnp.mean(jnp.sum(e * e, axis=-1))


# --------------------------------------------------------------------------------------------

_COMPILING = []


def start_numba_compile() -> None:
    """Compiles the numba peer in a background thread (XLA's compiles, meanwhile, release the
    GIL); ``walking_peers`` waits for it. A no-op without numba."""
    if pe.available("numba") and not _COMPILING:
        import threading

        th = threading.Thread(target=wp.numba_kernels, daemon=True)
        th.start()
        _COMPILING.append(th)


def _np(walk):
    return tuple(np.asarray(a) for a in walk)


def _best(fn, repeats: int) -> float:
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _max_err(pairs) -> tuple[float, float]:
    """Max of (Δt, Δx) over a list of (walk, reference walk) pairs."""
    errs = [wp.walk_errors(*w, *r) for w, r in pairs]
    return max(e[0] for e in errs), max(e[1] for e in errs)


def _cheapest(ladder, errors_of) -> tuple:
    """(setting, (Δt, Δx), tried): the first rung within (TARGET_T, TARGET_X), else the last."""
    tried = []
    for s in ladder:
        e = errors_of(s)
        tried.append({"setting": s, "touchdown_error": e[0], "state_error": e[1]})
        if e[0] <= TARGET_T and e[1] <= TARGET_X:
            return s, e, tried
    return ladder[-1], e, tried


def walking_peers(
    g, K, quick: bool, seed: int = 0, log=print, with_peers: bool = True, sizes=None
) -> dict:
    """The walking peers, jaxacro's accuracy and the gradient's cost (module docstring).

    Args:
      g: the gait (``experiments.common.walk.default_gait``); K: the gain (4,).
      quick: the small sizes (SIZES["quick"]); seed: the Monte-Carlo starts' seed.
      with_peers: also the numba and diffrax peers (the ``bench`` extra); scipy always runs.
      sizes: overrides of SIZES (batch, batch_diffrax, batch_grad, n_scipy, repeats, n_steps:
        the steps of the accuracy check and of the timing).
    Returns:
      {"peers": name → {traj_steps_per_s, touchdown_error, state_error, jaxacro_speedup,
       setting, agreement_with_jaxacro {touchdown, state}}, "speedup_vs_scipy",
       "gradient_over_forward", "gradient" {grad_s, forward_s, finite, batch, n_steps},
       "accuracy" {touchdown_time_max_err, state_max_err, by_u_max, saturation_active,
       n_steps, starts}, "jaxacro_traj_steps_per_s" (in this block), "timing" {...},
       "skipped": [notes]}.
    Raises:
      SolverError: a start where the old and the SPEC guards differ, or a peer that disagrees
        with jaxacro's walk.
    """
    from experiments.common import walk as WALK
    from jaxacro import montecarlo as MC

    sz = dict(SIZES["quick" if quick else "full"], **(sizes or {}))
    N = sz["n_steps"]
    B, reps, B_dfx = sz["batch"], sz["repeats"], sz["batch_diffrax"]
    Kj = jnp.asarray(K, dtype=jnp.float64)
    levels = (None, U_MAX)
    x_acc = SW.initial_states(g, ACC_DELTAS)
    n_acc = len(x_acc)
    x_mc = SW.initial_states(g, MC.draw(3 * B, seed, dq_span=WALK.MC_SPAN).delta_dq)
    data = {u: wp.WalkData(g, K, u) for u in levels}
    skipped = []
    use_numba = with_peers and pe.available("numba")
    use_diffrax = with_peers and pe.available("diffrax")
    if not with_peers:
        skipped.append("--no-peers: numba_rk4_hermite and diffrax_tsit5_event skipped")
    if with_peers and not use_numba:
        skipped.append("numba not installed (pip install .[bench]): numba_rk4_hermite skipped")
    if with_peers and not use_diffrax:
        skipped.append("diffrax not installed (pip install .[bench]): diffrax_tsit5_event skipped")

    # the reference, and the starts where the old and the SPEC guard agree
    t0 = time.perf_counter()
    ref = {u: wp.scipy_walks(data[u], x_acc, N, REF_RTOL)[:2] for u in levels}
    for u in levels:
        for i in range(n_acc):
            if not wp.guards_agree(data[u], ref[u][0][i], ref[u][1][i]):
                raise SolverError(
                    f"accuracy start δ = {ACC_DELTAS[i]} (u_max = {u}): the old and the SPEC "
                    "guard give different touchdowns; pick another start"
                )
    log(
        f"  walking reference (scipy DOP853 rtol {REF_RTOL:g}, events): "
        f"{time.perf_counter() - t0:.1f} s"
    )

    # the timing batch: the accuracy starts, then Monte-Carlo starts that walk (jaxacro's walk
    # decides; every contender is checked to walk them all below)
    xw = np.concatenate([x_acc, x_mc])
    t_mc = np.concatenate(
        [
            _np(jaxacro_walk(g, Kj, jnp.asarray(xw[i : i + B]), math.inf, N))[1]
            for i in range(0, 2 * B, B)
        ]
    )
    x_time = xw[: 2 * B][np.all(np.isfinite(t_mc), axis=1)]
    if x_time.shape[0] < B or not np.all(np.isfinite(t_mc[:n_acc])):
        raise SolverError(
            f"only {x_time.shape[0]} of {2 * B} starts walk {N} steps "
            f"(the accuracy starts included); {B} needed for the timing batch"
        )
    x_time = np.ascontiguousarray(x_time[:B])
    xt_j = jnp.asarray(x_time)

    # jaxacro's accuracy
    def ours_at(u):
        w = _np(jaxacro_walk(g, Kj, xt_j, math.inf if u is None else u, N))
        return w[0][:n_acc], w[1][:n_acc]

    ours = {u: ours_at(u) for u in levels}
    by_u = {}
    for u in levels:
        e = wp.walk_errors(*ours[u], *ref[u])
        by_u[WALK.umax_key(u)] = {"touchdown_time_max_err": e[0], "state_max_err": e[1]}
    acc_t, acc_x = _max_err([(ours[u], ref[u]) for u in levels])
    sat = _saturation_active(data[U_MAX], ref[U_MAX])
    log(
        f"  jaxacro walk vs reference: touchdown {acc_t:.2e} s, states {acc_x:.2e} "
        f"(saturation at ±{U_MAX:g} Nm active: {sat})"
    )

    # the peers at matched accuracy, checked against our walk
    peers = {}

    def settle(name, ladder, walk_of):
        s, e, tried = _cheapest(
            ladder, lambda s: _max_err([(walk_of(u, s), ref[u]) for u in levels])
        )
        agree = [
            wp.require_agreement(
                name,
                walk_of(u, s),
                ours[u],
                1.5 * (e[0] + by_u[WALK.umax_key(u)]["touchdown_time_max_err"]) + 1e-12,
                1.5 * (e[1] + by_u[WALK.umax_key(u)]["state_max_err"]) + 1e-12,
            )
            for u in levels
        ]
        peers[name] = {
            "touchdown_error": e[0],
            "state_error": e[1],
            "setting": s,
            "ladder": tried,
            "agreement_with_jaxacro": {
                "touchdown": max(a[0] for a in agree),
                "state": max(a[1] for a in agree),
            },
        }
        log(f"  {name}: setting {s}, touchdown {e[0]:.2e} s, states {e[1]:.2e}")
        return s

    s_scipy = settle(
        "scipy_dop853",
        wp.SCIPY_RTOL_LADDER,
        lambda u, s: wp.scipy_walks(data[u], x_acc, N, s)[:2],
    )
    n_sc = sz["n_scipy"]
    fns = {
        "jaxacro": (
            lambda: jax.block_until_ready(jaxacro_walk(g, Kj, xt_j, math.inf, N)),
            B,
        ),
        "scipy_dop853": (
            lambda: wp.scipy_walks(data[None], x_time[:n_sc], N, s_scipy),
            n_sc,
        ),
    }
    if use_numba:
        for th in _COMPILING:
            th.join()
        k = wp.numba_kernels()["walk_rk4"]

        def numba_walk(u, n, x0s=x_acc):
            d = data[u]
            return k(
                np.ascontiguousarray(x0s),
                N,
                n,
                d.cs,
                d.ws,
                d.xi,
                d.dxi,
                d.hg,
                d.t_end,
                d.wc,
                d.T,
            )[:2]

        n_numba = settle("numba_rk4_hermite", wp.NUMBA_STEP_LADDER, numba_walk)
        fns["numba_rk4_hermite"] = (lambda: numba_walk(None, n_numba, x_time), B)
    if use_diffrax:
        dfx = wp.diffrax_walker(g, K, N, wp.default_step_min(g))
        xd_j = jnp.asarray(x_time[:B_dfx])  # the accuracy starts first

        def diffrax_walk(u, tol):
            w = _np(jax.block_until_ready(dfx(xd_j, tol, math.inf if u is None else u)))
            return w[0][:n_acc], w[1][:n_acc]

        tol_dfx = settle("diffrax_tsit5_event", wp.DIFFRAX_TOL_LADDER, diffrax_walk)
        fns["diffrax_tsit5_event"] = (
            lambda: jax.block_until_ready(dfx(xd_j, tol_dfx, math.inf)),
            B_dfx,
        )
    # every timed walk must complete every step (the same work for all)
    for name, (fn, _) in fns.items():
        if not np.all(np.isfinite(np.asarray(fn()[1]))):
            raise SolverError(f"{name} does not walk all {N} steps from the timing starts")

    # the gradient's cost: reverse mode through the walk, over a forward walk of the same batch
    xg_j = xt_j[: sz["batch_grad"]]
    grad_fn = jax.jit(jax.grad(lambda K_: walk_loss(g, K_, xg_j, N)))
    gK = np.asarray(jax.block_until_ready(grad_fn(Kj)))

    def run_grad():
        return jax.block_until_ready(grad_fn(Kj))

    def run_forward():
        return jax.block_until_ready(jaxacro_walk(g, Kj, xg_j, math.inf, N))

    run_forward()  # compiled at this batch

    core = max(os.sched_getaffinity(0))
    best = {name: math.inf for name in [*fns, "gradient", "forward"]}
    with pe.pinned({core}):
        for _ in range(reps):
            for name, (fn, _) in fns.items():
                best[name] = min(best[name], _best(fn, 1))
            best["gradient"] = min(best["gradient"], _best(run_grad, 1))
            best["forward"] = min(best["forward"], _best(run_forward, 1))
    rate = {name: nb * N / best[name] for name, (_, nb) in fns.items()}
    ours_rate = rate["jaxacro"]
    for name in peers:
        peers[name]["traj_steps_per_s"] = rate[name]
        peers[name]["jaxacro_speedup"] = ours_rate / rate[name]
    for name, r in rate.items():
        log(f"  {name}: {r:.0f} trajectory-steps/s")
    ratio = best["gradient"] / best["forward"]
    finite = bool(np.all(np.isfinite(gK)))
    log(f"  gradient (reverse mode) / forward walk: {ratio:.2f} (finite: {finite})")
    for note in skipped:
        log(f"  note: {note}")
    return {
        "peers": peers,
        "speedup_vs_scipy": ours_rate / rate["scipy_dop853"],
        "jaxacro_traj_steps_per_s": ours_rate,
        "gradient_over_forward": ratio,
        "gradient": {
            "grad_s": best["gradient"],
            "forward_s": best["forward"],
            "finite": finite,
            "value": gK.tolist(),
            "batch": sz["batch_grad"],
            "n_steps": N,
            "mode": "reverse",
        },
        "accuracy": {
            "touchdown_time_max_err": acc_t,
            "state_max_err": acc_x,
            "by_u_max": by_u,
            "saturation_active": sat,
            "n_steps": N,
            "starts": [list(d) for d in ACC_DELTAS],
            "reference": f"scipy solve_ivp DOP853 rtol = atol = {REF_RTOL:g}, terminal events",
            "step_min": wp.default_step_min(g),
        },
        "timing": {
            "batch": B,
            "n_steps": N,
            "scipy_trajectories": n_sc,
            "pinned_core": core,
            "repeats": reps,
            "jaxacro_n_per_step": N_PER_STEP,
            "jaxacro_method": METHOD,
        },
        "targets": {"touchdown": TARGET_T, "state": TARGET_X},
        "skipped": skipped,
    }


def _saturation_active(d, ref) -> bool:
    """Whether |τ| reaches u_max anywhere on the reference's post-impact states or along
    (checked at the post-impact states and 200 points of each step of a rtol-1e-10 solve)."""
    from scipy.integrate import solve_ivp

    k = wp.python_kernels()
    cs = d.cs
    cs_free = cs[:11] + (math.inf,) + cs[12:]

    def f(t, x, c):
        return np.array(k["field"](t, x[0], x[1], x[2], x[3], c, d.xi, d.dxi, d.hg, d.t_end, d.wc))

    x_plus, t_td = ref
    for i in range(x_plus.shape[0]):
        for n in range(t_td.shape[1]):
            if not np.isfinite(t_td[i, n]):
                break
            sol = solve_ivp(
                lambda t, x: f(t, x, cs),
                (0.0, t_td[i, n]),
                x_plus[i, n],
                method="DOP853",
                rtol=1e-10,
                atol=1e-10,
                dense_output=True,
            )
            for t in np.linspace(0.0, t_td[i, n], 200):
                x = sol.sol(t)
                if np.any(np.abs(f(t, x, cs_free) - f(t, x, cs)) > 0):
                    return True
    return False


def _method_label(tm: dict) -> str:
    if tm.get("jaxacro_method", "rk4") == "rk4":
        return f"RK4 T/{tm['jaxacro_n_per_step']}"
    return "DOP853 kernel, 80 steps over 1.5 T"


def markdown(rec: dict) -> list[str]:
    """The walking peers' table (``walking_peers``' result) as markdown lines."""
    acc, tm = rec["accuracy"], rec["timing"]
    lines = [
        "",
        "## Walking peers (the same hybrid closed loop, SPEC §11 guard)",
        "",
        f"{tm['n_steps']} steps from {tm['batch']} Monte-Carlo starts that walk (scipy: "
        f"{tm['scipy_trajectories']} of them), unsaturated, one pinned core (core "
        f"{tm['pinned_core']}), best of {tm['repeats']}. Errors: max over {len(acc['starts'])} "
        f"starts × {acc['n_steps']} steps, unsaturated and at ±{U_MAX:g} Nm (saturation active: "
        f"{acc['saturation_active']}), against {acc['reference']}; each peer at the cheapest "
        f"setting within {TARGET_T:g} s / {TARGET_X:g}.",
        "",
        "| name | setting | trajectory-steps/s | jaxacro speedup | touchdown error [s] | "
        "state error | max diff vs jaxacro (t / x) |",
        "|---|---|---:|---:|---:|---:|---:|",
        f"| jaxacro (walk_batch, {_method_label(tm)}) | — | "
        f"{rec['jaxacro_traj_steps_per_s']:.0f} | 1 | {acc['touchdown_time_max_err']:.2e} | "
        f"{acc['state_max_err']:.2e} | — |",
    ]
    for name, p in rec["peers"].items():
        a = p["agreement_with_jaxacro"]
        lines.append(
            f"| {name} | {p['setting']} | {p['traj_steps_per_s']:.0f} | "
            f"{p['jaxacro_speedup']:.2f} | {p['touchdown_error']:.2e} | {p['state_error']:.2e} | "
            f"{a['touchdown']:.1e} / {a['state']:.1e} |"
        )
    gr = rec["gradient"]
    lines += [
        "",
        f"- speedup vs scipy: {rec['speedup_vs_scipy']:.0f}×; reverse-mode gradient of a walking "
        f"loss w.r.t. K / forward walk ({gr['batch']} starts, {gr['n_steps']} steps): "
        f"{rec['gradient_over_forward']:.2f} (gradient finite: {gr['finite']})",
        "- settings: scipy_dop853 rtol = atol; numba_rk4_hermite RK4 steps per T; "
        "diffrax_tsit5_event rtol = atol (PID)",
    ]
    lines += [f"- note: {n}" for n in rec["skipped"]]
    return lines

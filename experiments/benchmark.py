"""Throughput of the batched JAX rollout against a one-at-a-time scipy baseline.

    python -m experiments.benchmark [--quick] [--design NAME] --out DIR

The baseline is what a user would otherwise write: the same closed loop (docs/method.md §7:
e = T(x) − ξ_ref(t), τ2 = (K e − β)/α, the Acrobot dynamics (1)), written with scalar
Python/numpy and integrated one trajectory at a time by
``scipy.integrate.solve_ivp(method="RK45", rtol=1e-8, atol=1e-10)``. Both evaluate ξ_ref(t) by
the same cubic Hermite interpolation of the same reference grid, so they integrate the same ODE.

Matched accuracy: both final states are compared with a tight solution of the same ODE
(``solve_ivp`` DOP853, rtol = atol = 1e-12). For each fixed-step integrator of the rollout
(``INTEGRATORS``: classical RK4 and Dormand–Prince's 8th-order formula on the uniform grid, and
the 8th-order formula on the graded grid ``RolloutConfig(grading=5)``, whose steps shrink
towards the end of the step, where the closed loop gets fast and a uniform grid makes nearly all
of its error, and on the grid that equidistributes its local error along the hardest of 256
screening draws of another seed, ``design_grids``; docs/performance.md §1) the step count is
the smallest on a ladder whose worst final-state error ‖x(T) − x_tight(T)‖∞ over the accuracy
set is not larger than the scipy baseline's; all errors are reported. Rows are named
``jax_<integrator>_batched``.

Test case (a decision: the paper gives none): the paper's, velocity errors δ uniform in ±20%,
the H2-sampling design, no saturation (the saturated closed loop has a kink in its vector field,
where a fixed-step RK4 drops to low order and an adaptive solver needs step rejections: a
different comparison). Initial errors that leave the regular region within the step (a flag) are
replaced by fresh draws, so that both integrators run on trajectories that stay meaningful.

Devices: the process itself has one XLA CPU device (a process with several runs a single
device's batch about 20% slower); batches of 1024 and more are also timed split over one CPU
device per core in a child process (rows ``jax_<method>_batched_<n>_devices``), next to the
single-device rows ``jax_<method>_batched``. The scipy baseline, the single-device rows and the
peers are timed with every thread of the process pinned to one core (``pinned_core``, the
highest allowed), so that they are one-core numbers without ``taskset``; the multi-device rows
use every allowed core.

Timings: compile first, then the best of several repeats (``block_until_ready``) for batch sizes
from 1 to 8192 (16384 in the full run); the scipy rate is measured in the same process on the
accuracy set. Also timed: the gradient of a 1024-trajectory loss with respect to K against one
forward batch, and stripped-down kernels that say where the time goes.

Peers (``experiments/common/peers.py``; the optional ``bench`` extra, skipped with a note when not
installed): diffrax (RK4 tableau, Tsit5 fixed, Tsit5 adaptive) and numba (scalar loop,
structure-of-arrays loop, 256- and 512-bit builds) on the same closed loop, each at the cheapest
setting that reaches the scipy baseline's accuracy, timed with our rollout at the same batch on
one pinned core, interleaved, best of 7 (3 with --quick).


Writes DIR/benchmark.json (``rows``: name, method, batch, steps, rollouts_per_s, final_error,
ns_per_stage; ``speedup_vs_scipy``: the best single-device batched rate over the scipy rate, its
row in ``best``; ``speedup_vs_scipy_all_devices``; ``gradient`` (of the best row's integrator)
and ``gradients`` per integrator (batch, steps, forward_s, grad_s, ratio = grad_s / forward_s of
the faster ``mode``, ``modes`` → reverse/forward → {grad_s, ratio, max_rel_diff_vs_reverse});
``peers``: name → {rollouts_per_s, final_error, jaxacro_speedup} at batch 1024, with
``peer_rows`` (every batch, per-stage ns and operation counts) and ``peer_details``;
``walking``: the multi-step walk (``experiments.common.walk.throughput``: batched_traj_steps_per_s,
single_traj_steps_per_s, rows, …) and its peers at matched accuracy
(``experiments.common.walk_bench``: ``peers`` → scipy_dop853 / diffrax_tsit5_event /
numba_rk4_hermite → {traj_steps_per_s, touchdown_error, state_error, jaxacro_speedup, setting,
agreement_with_jaxacro}, ``speedup_vs_scipy``, ``gradient_over_forward``, ``accuracy``
{touchdown_time_max_err, state_max_err, by_u_max, …}) and DIR/benchmark.md.
"""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time

ALL_CORES = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
if __name__ == "__main__" and len(ALL_CORES) > 1:
    # Run as a script, the process is pinned to one core before JAX starts (as under
    # ``taskset``): XLA sizes its thread pool by the cores it may use, and a one-device batch
    # whose loops are split over a pool pinned later to one core runs ~1.7× slower. The
    # multi-device rows run in a child on every core (``devices_rows``).
    os.sched_setaffinity(0, {ALL_CORES[-1]})

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import Mesh, NamedSharding, PartitionSpec  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402

import jaxacro  # noqa: E402, F401  (float64)
from experiments.common import cli  # noqa: E402
from experiments.common import peers as peers  # noqa: E402
from jaxacro import designs, gradient, model  # noqa: E402
from jaxacro import reference as R  # noqa: E402
from jaxacro import rollout as ro  # noqa: E402
from jaxacro.fastmath import arctan, compiler_options, kernel_jit, sincos  # noqa: E402
from jaxacro.integrators import TABLEAUX  # noqa: E402

STEP_LADDER = (64, 96, 128, 160, 192, 256, 384, 512, 1024, 2048)
# the fixed-step integrators timed: name → (``RolloutConfig.method``, ``grading``) and ladders;
# grading "equidistributed": ``RolloutConfig(density=…)`` from ``design_grids``
EQUI = "equidistributed"
INTEGRATORS = {
    "rk4": ("rk4", 1.0),
    "dop853": ("dop853", 1.0),
    "dop853_graded": ("dop853", 5.0),
    "dop853_equi": ("dop853", EQUI),
}
LADDERS = {
    "rk4": STEP_LADDER,
    "dop853": (10, 11, 12, 14, 16, 20, 24, 32, 48, 64, 80, 96, 128),
    "dop853_graded": (16, 20, 24, 28, 32, 36, 40, 44, 48, 56, 64, 80),
    "dop853_equi": (16, 18, 20, 22, 24, 26, 28, 32, 36, 40, 48, 64),
}
# the equidistributed grid is measured along the HARDEST of SCREEN draws of the same error range
# (smallest min |s(q)|: the closed loop gets fast near s = 0) with the seed --seed + SCREEN_SEED
SCREEN, HARDEST, SCREEN_SEED = 256, 4, 1000


# the integrators whose gradient is also timed in forward mode (jaxacro.gradient): only RK4, since
# through the 12-stage DOP853 step it costs hundreds of forward batches on XLA:CPU and minutes of
# compilation (docs/performance.md §4)
FORWARD_MODE_TIMED = ("rk4",)


def design_grids(P, ref, K, seed: int) -> dict:
    """name → ``RolloutConfig.density`` of the equidistributed integrators (``INTEGRATORS``):
    ``rollout.equidistributing_density`` along the ``HARDEST`` of ``SCREEN`` draws (a seed
    other than the accuracy set's), so that the grid is not fitted to the trajectories it is
    tested on."""
    screen = ro.initial_state(ref, sample_regular_errors(P, ref, K, SCREEN, seed + SCREEN_SEED))
    s = ro.rollout_batch(P, ref, K, screen, cfg=ro.RolloutConfig(n_steps=512), save="summary")
    hard = np.asarray(screen)[np.argsort(np.asarray(s.min_abs_s))[:HARDEST]]
    return {
        m: ro.equidistributing_density(P, ref, K, hard, method=method)
        for m, (method, grading) in INTEGRATORS.items()
        if grading == EQUI
    }


def integrator_config(name: str, n_steps: int, grids: dict | None = None) -> ro.RolloutConfig:
    """The ``RolloutConfig`` of a benchmark integrator (a key of ``INTEGRATORS``; grids: from
    ``design_grids``, needed by the equidistributed ones)."""
    method, grading = INTEGRATORS[name]
    if grading == EQUI:
        return ro.RolloutConfig(n_steps=n_steps, method=method, density=grids[name])
    return ro.RolloutConfig(n_steps=n_steps, method=method, grading=grading)


# --------------------------------------------------------------------------------------------
# The baseline: the closed loop in scalar Python/numpy, one trajectory at a time


class NumpyClosedLoop:
    """dx/dt of the tracking closed loop (docs/method.md §7) for ``solve_ivp``: scalar numpy.

    Same equations as ``jaxacro.rollout`` (ξ = T(x), α, β of docs/method.md §2, plant of paper
    (1)); the reference ξ_ref(t) is the cubic Hermite interpolant of ``ref.xi`` / ``ref.dxi``.

    Args:
      params: plant (= controller) parameters.
      ref: the reference step.
      K: gain, shape (4,) (u = K e).
      u_max: saturation level [Nm] or None.
    """

    def __init__(self, params: model.Params, ref: R.Reference, K, u_max: float | None = None):
        th = model.theta(params)
        self.t1, self.t2, self.t3 = float(th.theta1), float(th.theta2), float(th.theta3)
        self.g4, self.g5 = float(th.g * th.theta4), float(th.g * th.theta5)
        s = self.t1 + self.t2
        self.c = (self.t2 - self.t1) / math.sqrt(s * s - 4 * self.t3**2)
        self.k = math.sqrt((s - 2 * self.t3) / (s + 2 * self.t3))
        self.K = [float(v) for v in np.asarray(K)]
        self.u_max = None if u_max is None else float(u_max)
        self.T = float(ref.T)
        self.n = int(ref.t.shape[0]) - 1
        self.h = self.T / self.n
        self.xi = np.asarray(ref.xi)
        self.dxi = np.asarray(ref.dxi)

    def xi_ref(self, t: float) -> np.ndarray:
        t = min(max(t, 0.0), self.T)
        i = min(max(int(t / self.h), 0), self.n - 1)
        s = t / self.h - i
        s2, s3 = s * s, s * s * s
        return (
            (2 * s3 - 3 * s2 + 1) * self.xi[i]
            + (s3 - 2 * s2 + s) * self.h * self.dxi[i]
            + (-2 * s3 + 3 * s2) * self.xi[i + 1]
            + (s3 - s2) * self.h * self.dxi[i + 1]
        )

    def __call__(self, t: float, x: np.ndarray) -> np.ndarray:
        q1, q2, dq1, dq2 = x
        s1, c1, s2, c2 = math.sin(q1), math.cos(q1), math.sin(q2), math.cos(q2)
        s12, c12 = math.sin(q1 + q2), math.cos(q1 + q2)
        t1, t2, t3, g4, g5, k = self.t1, self.t2, self.t3, self.g4, self.g5, self.k
        d11 = t1 + t2 + 2 * t3 * c2
        d12 = t2 + t3 * c2
        d22 = t2
        det = d11 * d22 - d12 * d12
        r1 = g4 * c1 + g5 * c12
        r2 = g5 * c12
        branch = 0.5 * q2 + math.atan((k - 1) * s2 / ((1 + k) + (1 - k) * c2))
        xi1 = q1 + 0.5 * q2 + self.c * branch
        xr = self.xi_ref(t)
        e = (
            xi1 - xr[0],
            d11 * dq1 + d12 * dq2 - xr[1],
            g4 * s1 + g5 * s12 - xr[2],
            r1 * dq1 + r2 * dq2 - xr[3],
        )
        alpha = (d11 * r2 - d12 * r1) / det
        hh = t3 * s2
        f1 = hh * (2 * dq1 * dq2 + dq2 * dq2) + g4 * s1 + g5 * s12
        f2 = -hh * dq1 * dq1 + g5 * s12
        a1 = (d22 * f1 - d12 * f2) / det
        a2 = (d11 * f2 - d12 * f1) / det
        beta = -g4 * s1 * dq1 * dq1 - g5 * s12 * (dq1 + dq2) ** 2 + r1 * a1 + r2 * a2
        w = self.K[0] * e[0] + self.K[1] * e[1] + self.K[2] * e[2] + self.K[3] * e[3]
        tau = (w - beta) / alpha
        if self.u_max is not None:
            tau = min(max(tau, -self.u_max), self.u_max)
        return np.array([dq1, dq2, a1 - d12 / det * tau, a2 + d11 / det * tau])


def scipy_final_state(loop: NumpyClosedLoop, x0, method="RK45", rtol=1e-8, atol=1e-10):
    """x(T) of one trajectory by ``solve_ivp``; returns (x(T) (4,), number of RHS evaluations)."""
    sol = solve_ivp(
        loop, (0.0, loop.T), np.asarray(x0, dtype=float), method=method, rtol=rtol, atol=atol
    )
    if not sol.success:
        raise ValueError(f"solve_ivp failed: {sol.message}")
    return sol.y[:, -1], int(sol.nfev)


# --------------------------------------------------------------------------------------------
# Timing helpers


def best_time(fn, repeats: int, number: int = 1) -> float:
    """Best wall time of ``fn()`` over ``repeats`` (each the mean of ``number`` calls) [s]."""
    jax.block_until_ready(fn())  # compile / warm up
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(number):
            jax.block_until_ready(fn())
        best = min(best, (time.perf_counter() - t0) / number)
    return best


def design_gain(name: str, ref: R.Reference) -> np.ndarray:
    """The gain K of a named design of the registry (``jaxacro.designs``) for this step."""
    from jaxacro import designs

    return designs.gain(name, ref)


def sample_regular_errors(P, ref, K, n: int, seed: int, span: float = 0.2):
    """n velocity errors δ ∈ ±span (uniform) whose closed-loop rollout raises no flag."""
    rng = np.random.default_rng(seed)
    keep = []
    while sum(len(k) for k in keep) < n:
        d = rng.uniform(-span, span, size=(max(2 * n, 64), 2))
        s = ro.rollout_batch(
            P, ref, K, ro.initial_state(ref, d), cfg=ro.RolloutConfig(n_steps=512), save="summary"
        )
        keep.append(d[~np.asarray(s.flags.failed)])
    return np.concatenate(keep)[:n]


# --------------------------------------------------------------------------------------------
# Where the time goes: stripped-down kernels with the same scan structure as the rollout


def _rk4_scan(field, x0s, n_steps, T, inputs):
    h = T / n_steps

    def step(x, xr):
        xa, xb, xc = xr
        k1 = field(x, xa)
        k2 = field(x + 0.5 * h * k1, xb)
        k3 = field(x + 0.5 * h * k2, xb)
        k4 = field(x + h * k3, xc)
        return x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4), None

    run = jax.vmap(lambda x: jax.lax.scan(step, x, inputs)[0])
    return run(x0s)


def _stripped_kernels(P, ref, K):
    """Named jitted functions x0s → x(T): subsets of the closed-loop work (see breakdown)."""
    cc = ro.consts(model.theta(P))

    def trig_only(x, xr):  # the four sin/cos of a stage and nothing else
        s1, c1 = sincos(x[0])
        s2, c2 = sincos(x[1])
        return jnp.stack([s1, c1, s2, c2]) * 1e-9

    def plant_only(x, xr):  # open loop (τ2 = 0): trig + the dynamics (1)
        s1, c1 = sincos(x[0])
        s2, c2 = sincos(x[1])
        s12 = s1 * c2 + c1 * s2
        d11 = cc.t1 + cc.t2 + 2 * cc.t3 * c2
        d12 = cc.t2 + cc.t3 * c2
        det = d11 * cc.t2 - d12 * d12
        h = cc.t3 * s2
        f1 = h * (2 * x[2] * x[3] + x[3] ** 2) + cc.g4 * s1 + cc.g5 * s12
        f2 = -h * x[2] ** 2 + cc.g5 * s12
        return jnp.stack([x[2], x[3], (cc.t2 * f1 - d12 * f2) / det, (d11 * f2 - d12 * f1) / det])

    def trig_jnp(x, xr):  # the same four with jnp.sin / jnp.cos (XLA's float64 kernels)
        return jnp.stack([jnp.sin(x[0]), jnp.cos(x[0]), jnp.sin(x[1]), jnp.cos(x[1])]) * 1e-9

    def atan_fast(x, xr):  # the one arctan of ξ1 = p(q) per stage
        return jnp.stack([arctan(x[0]), x[1], x[2], x[3]]) * 1e-9

    def atan_jnp(x, xr):  # XLA's own (libm's atan2: its atan kernel is wrong at 512 bits)
        return jnp.stack([jnp.arctan2(x[0], 1.0 + 0.0 * x[0]), x[1], x[2], x[3]]) * 1e-9

    def closed_loop(x, xr):  # the rollout's fused controller + plant kernel
        return ro.closed_loop_field(P, x, xr, K)

    return {
        "2 sincos per stage (fastmath)": trig_only,
        "2 sincos per stage (jnp.sin/cos)": trig_jnp,
        "1 arctan per stage (fastmath)": atan_fast,
        "1 arctan per stage (jnp.arctan)": atan_jnp,
        "plant only (open loop τ2 = 0, fastmath trig)": plant_only,
        "closed-loop kernel only (no flags / summary)": closed_loop,
    }


def breakdown(P, ref, K, x0s, n_steps: int, repeats: int) -> list[dict]:
    """ns per RK4 stage per trajectory of the full rollout, of stripped kernels with the same
    scan/vmap structure, and of the reference lookup (done once per batch)."""
    xi = jax.vmap(lambda t: R.reference_xi(ref, t))(ro.stage_times(ref, n_steps))
    inputs = (xi[0:-1:2], xi[1::2], xi[2::2])
    B = x0s.shape[0]
    Kj = jnp.asarray(K)

    def full(x0s=x0s):
        return ro.rollout_batch(
            P, ref, Kj, x0s, cfg=ro.RolloutConfig(n_steps=n_steps), save="summary"
        ).x_final

    t = best_time(full, repeats)
    out = [
        {
            "kernel": "full rollout (rollout_batch, summary: kernel + flags + summary)",
            "ns_per_stage_per_traj": t / (4 * n_steps * B) * 1e9,
            "rollouts_per_s": B / t,
        }
    ]
    for name, field in _stripped_kernels(P, ref, jnp.asarray(K)).items():
        # compiled like the rollout (fastmath.kernel_jit: 512-bit vectors on the CPU)
        fn = kernel_jit(lambda x0s, f=field: _rk4_scan(f, x0s, n_steps, ref.T, inputs))
        t = best_time(lambda fn=fn: fn(x0s), repeats)
        out.append(
            {
                "kernel": name,
                "ns_per_stage_per_traj": t / (4 * n_steps * B) * 1e9,
                "rollouts_per_s": B / t,
            }
        )
    lookup = jax.jit(
        lambda: jax.vmap(lambda t: R.reference_xi(ref, t))(ro.stage_times(ref, n_steps))
    )
    t = best_time(lookup, repeats)
    out.append(
        {
            "kernel": "reference lookup (once per batch, all stages)",
            "ns_per_stage_per_traj": t / (4 * n_steps * B) * 1e9,
            "rollouts_per_s": None,
            "seconds_per_batch": t,
        }
    )
    return out


# --------------------------------------------------------------------------------------------


def where_time_goes(bd: list[dict], n_steps: int) -> str:
    """A sentence on the breakdown (from the measured rows)."""
    ns = {r["kernel"]: r["ns_per_stage_per_traj"] for r in bd}
    full = bd[0]["ns_per_stage_per_traj"]
    kern = ns["closed-loop kernel only (no flags / summary)"]
    trig = ns["2 sincos per stage (fastmath)"]
    atan = ns["1 arctan per stage (fastmath)"]
    plant = ns["plant only (open loop τ2 = 0, fastmath trig)"]
    slow = ns["2 sincos per stage (jnp.sin/cos)"] + ns["1 arctan per stage (jnp.arctan)"]
    look = next(r for r in bd if r["kernel"].startswith("reference lookup"))
    return (
        f"Where the time goes (per RK4 stage and trajectory, {n_steps} steps): the full rollout "
        f"costs {full:.1f} ns, of which the closed-loop kernel is {kern:.1f} ns "
        f"({100 * kern / full:.0f}%; the rest is the per-step flags, freezing and summary). "
        f"Within a stage-like scan, the two sin/cos alone cost {trig:.1f} ns and the arctan "
        f"{atan:.1f} ns (with XLA's jnp.sin/cos/arctan: {slow:.1f} ns together); the open-loop "
        f"plant with its trig {plant:.1f} ns, so the controller (ξ = T(x), α, β, K e, the 2×2 "
        f"solve in closed form) adds about {max(kern - plant, 0):.1f} ns. The reference ξ_ref "
        f"is looked up once per batch for all stage times ({look['seconds_per_batch'] * 1e3:.2f}"
        f" ms per batch), not per trajectory. Stripped kernels include the scan's own cost, so "
        f"the parts do not add up exactly."
    )


def matched_steps(P, ref, Kj, x0_acc, x_tight, err_target: float, method: str, grids=None):
    """(steps, final error, ladder rows): the smallest step count of ``LADDERS[method]`` whose
    worst final-state error against the tight solutions is at most err_target (else the last)."""
    ladder = []
    for n in LADDERS[method]:
        cfg = integrator_config(method, n, grids)
        xf = ro.rollout_batch(P, ref, Kj, jnp.asarray(x0_acc), cfg=cfg, save="summary").x_final
        err = float(np.max(np.abs(np.asarray(xf) - x_tight)))
        ladder.append({"steps": n, "final_error": err})
        if err <= err_target:
            break
    return ladder[-1]["steps"], ladder[-1]["final_error"], ladder


def _shard(x0s):
    """x0s (B, 4) split over all local devices along the batch (if B divides evenly)."""
    n = jax.local_device_count()
    if n < 2 or x0s.shape[0] % n:
        return None
    mesh = Mesh(np.array(jax.local_devices()), ("batch",))
    return jax.device_put(x0s, NamedSharding(mesh, PartitionSpec("batch", None)))


def time_rollouts(P, ref, Kj, x0s, cfg: ro.RolloutConfig, repeats: int) -> float:
    """Best time of one ``rollout_batch`` of x0s (summary) [s]; batches below 256 are timed as
    the mean of several calls."""
    B = x0s.shape[0]

    def fn():
        return ro.rollout_batch(P, ref, Kj, x0s, cfg=cfg, save="summary").x_final

    return best_time(fn, repeats, number=max(1, 256 // B) if B < 256 else 1)


def _row(name: str, m: str, B: int, n: int, err: float, t: float) -> dict:
    """A row of ``benchmark.json`` → ``rows`` for integrator m at batch B (n steps, t seconds)."""
    return {
        "name": name,
        "method": INTEGRATORS[m][0],
        "integrator": m,
        "grading": INTEGRATORS[m][1],
        "batch": B,
        "steps": n,
        "rollouts_per_s": B / t,
        "final_error": err,
        "seconds": t,
        "ns_per_stage": t / (B * n * TABLEAUX[INTEGRATORS[m][0]].stages) * 1e9,
    }


def devices_rows(K, x0_all, matched: dict, grids: dict, batches: list, repeats: int) -> list:
    """The rows ``jax_<integrator>_batched_<n>_devices``: each batch split over one XLA CPU
    device per core, timed in a child process (``_devices_child``). The device count is fixed
    when JAX starts, and a process with several CPU devices runs a single device's batch about
    20% slower (measured): so the one-device rows are timed here, with one device."""
    with tempfile.TemporaryDirectory() as d:
        spec = {
            "K": np.asarray(K).tolist(),
            "x0": np.asarray(x0_all[: max(batches)]).tolist(),
            "matched": {m: [int(n), float(err)] for m, (n, err, _) in matched.items()},
            "grids": {m: list(g) for m, g in grids.items()},
            "batches": list(batches),
            "repeats": repeats,
        }
        path = os.path.join(d, "spec.json")
        with open(path, "w") as f:
            json.dump(spec, f)
        flags = os.environ.get("XLA_FLAGS", "")
        env = dict(
            os.environ,
            XLA_FLAGS=f"{flags} --xla_force_host_platform_device_count={len(ALL_CORES)}".strip(),
        )
        code = f"from experiments.benchmark import _devices_child; _devices_child({path!r})"
        cores = set(ALL_CORES) or None
        out = subprocess.run(
            [sys.executable, "-c", code],
            env=env,
            capture_output=True,
            text=True,
            check=False,
            preexec_fn=(lambda: os.sched_setaffinity(0, cores)) if cores else None,
        )
    if out.returncode != 0:
        raise RuntimeError(f"the multi-device child failed: {out.stderr.strip()[-300:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _devices_child(path: str) -> None:
    """The child of ``devices_rows``: prints the rows as one JSON line."""
    with open(path) as f:
        spec = json.load(f)
    P = model.DEFAULT_PARAMS
    ref = R.pseudo_passive_step(P)
    Kj = jnp.asarray(spec["K"])
    grids = {m: tuple(g) for m, g in spec["grids"].items()}
    rows = []
    for B in spec["batches"]:
        xs = _shard(jnp.asarray(np.asarray(spec["x0"])[:B]))
        if xs is None:
            continue
        for m, (n, err) in spec["matched"].items():
            t = time_rollouts(P, ref, Kj, xs, integrator_config(m, n, grids), spec["repeats"])
            rows.append(
                _row(f"jax_{m}_batched_{jax.local_device_count()}_devices", m, B, n, err, t)
            )
    print(json.dumps(rows))


def run_benchmark(
    quick: bool = False,
    design: str = "h2-sampling",
    seed: int = 0,
    log=print,
    with_peers: bool = True,
) -> dict:
    P = model.DEFAULT_PARAMS
    ref = R.pseudo_passive_step(P)
    K = np.asarray(design_gain(design, ref), dtype=float)
    # the core of the one-core timings (scipy, the single-device rows, the peers)
    core = max(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 0
    Kj = jnp.asarray(K)
    repeats = 3 if quick else 7
    # the accuracy set: large enough that its worst case speaks for the timed batches
    n_acc = 32 if quick else 64
    batches = (
        [1, 16, 256, 1024, 4096] if quick else [1, 4, 16, 64, 256, 1024, 2048, 4096, 8192, 16384]
    )
    B_max = max(batches)

    # accuracy set and the scipy baseline
    deltas = sample_regular_errors(P, ref, Kj, max(B_max, 1024), seed)
    x0_all = np.asarray(ro.initial_state(ref, deltas))
    x0_acc = x0_all[:n_acc]
    loop = NumpyClosedLoop(P, ref, K)
    log(
        f"design {design}, K = {np.array2string(K, precision=6)}; "
        f"tight solutions (DOP853, rtol 1e-12) of {n_acc} trajectories ..."
    )
    x_tight = np.array([scipy_final_state(loop, x0, "DOP853", 1e-12, 1e-12)[0] for x0 in x0_acc])
    log("scipy RK45 baseline ...")
    # per trajectory, the best of several repeats (robust to other load on the machine)
    times = np.full(n_acc, math.inf)
    with peers.pinned({core}):
        for _ in range(2 if quick else 5):
            for i, x0 in enumerate(x0_acc):
                t0 = time.perf_counter()
                res_i = scipy_final_state(loop, x0)
                times[i] = min(times[i], time.perf_counter() - t0)
    res = [scipy_final_state(loop, x0) for x0 in x0_acc]
    t_scipy = float(np.mean(times))
    x_scipy = np.array([r[0] for r in res])
    nfev = [r[1] for r in res]
    del res_i
    err_scipy = float(np.max(np.abs(x_scipy - x_tight)))
    rate_scipy = 1.0 / t_scipy

    # matched accuracy: per integrator, the smallest step count not less accurate than scipy
    log("equidistributed grids along the hardest screening draws ...")
    grids = design_grids(P, ref, Kj, seed)
    matched = {m: matched_steps(P, ref, Kj, x0_acc, x_tight, err_scipy, m, grids) for m in LADDERS}
    n_match, err_jax, ladder = matched["rk4"]
    log(
        f"scipy RK45: {rate_scipy:.1f} rollouts/s, mean nfev {np.mean(nfev):.0f}, "
        f"final error {err_scipy:.2e}; "
        + "; ".join(
            f"JAX {m} matched at {n} steps (final error {e:.2e})"
            for m, (n, e, _) in matched.items()
        )
    )

    rows = [
        {
            "name": "scipy_rk45_one_at_a_time",
            "batch": 1,
            "steps": float(np.mean(nfev)) / 6,
            "nfev": float(np.mean(nfev)),
            "rollouts_per_s": rate_scipy,
            "final_error": err_scipy,
        }
    ]
    for B in batches:
        x0s = jnp.asarray(x0_all[:B])
        for m, (n, err, _) in matched.items():
            name = f"jax_{m}_batched"
            # one device on one core (every thread pinned: XLA's pool would spread a single
            # device's loops over the cores)
            with peers.pinned({core}):
                t = time_rollouts(P, ref, Kj, x0s, integrator_config(m, n, grids), repeats)
            rows.append(_row(name, m, B, n, err, t))
            log(
                f"  batch {B:6d} {name}: {B / t:12.1f} rollouts/s "
                f"({B / t / rate_scipy:8.1f}× scipy)"
            )
    if len(ALL_CORES) > 1:
        log(f"  the same batches split over {len(ALL_CORES)} CPU devices (a child process) ...")
        for r in devices_rows(
            K, x0_all, matched, grids, [B for B in batches if B >= 1024], repeats
        ):
            rows.append(r)
            log(
                f"  batch {r['batch']:6d} {r['name']}: {r['rollouts_per_s']:12.1f} rollouts/s "
                f"({r['rollouts_per_s'] / rate_scipy:8.1f}× scipy)"
            )
    one_device = [r for r in rows if r["name"] in {f"jax_{m}_batched" for m in LADDERS}]
    top = max(one_device, key=lambda r: r["rollouts_per_s"])
    best_all = max(r["rollouts_per_s"] for r in rows if r["name"].startswith("jax_"))

    # gradient of a batch loss with respect to K against one forward batch (B = 1024), in both
    # modes where affordable (jaxacro.gradient); grad_s / ratio: the faster mode
    Bg = 1024
    x0g = jnp.asarray(x0_all[:Bg])
    gradients = {}
    for m, (n, _, _) in matched.items():
        cfg = integrator_config(m, n, grids)

        def loss(K_, cfg=cfg):
            s = ro.rollout_batch(P, ref, K_, x0g, cfg=cfg, save="summary")
            return jnp.mean(jnp.sum(s.e_final**2, axis=-1)) + 1e-3 * jnp.mean(s.peak_tau)

        # both compiled with the rollout's own compile options (fastmath.kernel_jit)
        fwd = kernel_jit(loss)
        t_fwd = best_time(lambda fwd=fwd: fwd(Kj), repeats)
        t_modes, g_modes = {}, {}
        for mode in ("reverse", "forward") if m in FORWARD_MODE_TIMED else ("reverse",):
            grad = kernel_jit(gradient.grad(loss, mode))
            t_modes[mode] = best_time(lambda grad=grad: grad(Kj), repeats)
            g_modes[mode] = np.asarray(grad(Kj))
        g_rev = g_modes["reverse"]
        mode = min(t_modes, key=t_modes.get)
        t_grad = t_modes[mode]
        gradients[m] = {
            "batch": Bg,
            "steps": n,
            "forward_s": t_fwd,
            "grad_s": t_grad,
            "ratio": t_grad / t_fwd,
            "mode": mode,
            "modes": {
                k: {
                    "grad_s": t,
                    "ratio": t / t_fwd,
                    "max_rel_diff_vs_reverse": float(
                        np.max(np.abs(g_modes[k] - g_rev) / np.abs(g_rev))
                    ),
                }
                for k, t in t_modes.items()
            },
        }
        log(
            f"gradient of a {Bg}-trajectory loss ({m}, {n} steps): "
            + ", ".join(f"{k} mode {t * 1e3:.1f} ms = {t / t_fwd:.2f}×" for k, t in t_modes.items())
            + f" the forward batch ({t_fwd * 1e3:.1f} ms)"
        )

    # where the time goes
    Bb = 4096 if not quick else 1024
    bd = breakdown(P, ref, K, jnp.asarray(x0_all[:Bb]), n_match, repeats)
    full_ns = bd[0]["ns_per_stage_per_traj"]
    for r in bd:
        r["fraction_of_rollout"] = r["ns_per_stage_per_traj"] / full_ns
    notes = where_time_goes(bd, n_match)
    log(notes)

    # the peers (diffrax, numba; experiments/common/peers.py) on the same closed loop, one pinned
    # core
    peer_res = None
    if with_peers:
        log("peers on one pinned core (diffrax, numba) ...")

        m_top, n_top = top["integrator"], top["steps"]

        def ours(x0s):
            cfg = integrator_config(m_top, n_top, grids)
            s = ro.rollout_batch(P, ref, Kj, jnp.asarray(x0s), cfg=cfg, save="summary")
            return np.asarray(s.x_final)

        peer_res = peers.run_peers(
            P,
            ref,
            K,
            x0_all=x0_all,
            x0_acc=x0_acc,
            x_tight=x_tight,
            target_error=err_scipy,
            ours=ours,
            ours_evals=TABLEAUX[INTEGRATORS[m_top][0]].stages * n_top,
            rk4_ladder=STEP_LADDER,
            batches=(1024,) if quick else (1024, 8192),
            repeats=3 if quick else 7,
            log=log,
        )

    return {
        "machine": {
            "cpus": os.cpu_count(),
            "devices": jax.local_device_count(),
            "platform": platform.platform(),
            "processor": platform.processor(),
            "jax": jax.__version__,
            "backend": jax.default_backend(),
        },
        "design": design,
        "K": K,
        "u_max": None,
        "delta_span": 0.2,
        "seed": seed,
        "quick": quick,
        "baseline": {
            "method": "solve_ivp RK45",
            "rtol": 1e-8,
            "atol": 1e-10,
            "trajectories": n_acc,
            "seconds_per_trajectory": t_scipy,
            "mean_nfev": float(np.mean(nfev)),
            "final_error": err_scipy,
        },
        "tight_reference": {"method": "solve_ivp DOP853", "rtol": 1e-12, "atol": 1e-12},
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "compiler_options": compiler_options(),
        "pinned_core": core,
        "jax": {
            "integrator": "fixed-step RK4 (lax.scan, vmap)",
            "steps": n_match,
            "final_error": err_jax,
            "step_ladder": ladder,
            "methods": {
                m: {"steps": n, "final_error": e, "step_ladder": lad}
                for m, (n, e, lad) in matched.items()
            },
        },
        "rows": rows,
        "speedup_vs_scipy": top["rollouts_per_s"] / rate_scipy,
        "best": {
            k: top[k]
            for k in ("name", "method", "integrator", "grading", "batch", "steps", "rollouts_per_s")
        },
        "speedup_vs_scipy_all_devices": best_all / rate_scipy,
        "gradient": gradients[top["integrator"]],
        "gradients": gradients,
        "breakdown": bd,
        "notes": notes,
        **(
            {}
            if peer_res is None
            else {
                "peers": peer_res["peers"],
                "peer_rows": peer_res["rows"],
                "peer_details": {k: v for k, v in peer_res.items() if k not in ("peers", "rows")},
            }
        ),
    }


def write_markdown(res: dict, path) -> None:
    """DIR/benchmark.md: the summary, the rows, the step ladder, the breakdown, the peers."""
    b, machine = res["baseline"], res["machine"]
    case = (
        f"Design {res['design']}, no saturation, velocity errors δ uniform in ±20% (flag-free "
        f"draws), default parameters; {machine['cpus']} CPU core(s), {machine['platform']}."
    )
    lines = [
        "# Rollout throughput: batched JAX rollout against one-at-a-time scipy RK45",
        "",
        case,
        "",
        f"- scipy baseline: `solve_ivp` RK45, rtol {b['rtol']:g}, atol {b['atol']:g}: "
        f"{1 / b['seconds_per_trajectory']:.1f} rollouts/s (mean {b['mean_nfev']:.0f} RHS "
        f"evaluations), worst final-state error {b['final_error']:.2e}",
        f"- JAX: RK4 with {res['jax']['steps']} steps, worst final-state error "
        f"{res['jax']['final_error']:.2e} (errors against DOP853 rtol 1e-12, "
        f"over {b['trajectories']} trajectories)",
        "- JAX, all integrators: "
        + "; ".join(
            f"{m} with {v['steps']} steps, error {v['final_error']:.2e}"
            for m, v in res["jax"]["methods"].items()
        ),
        f"- **speedup (best single-device batched rate / scipy rate): "
        f"{res['speedup_vs_scipy']:.0f}×** ({res['best']['name']}, batch {res['best']['batch']}"
        f"; all devices: {res['speedup_vs_scipy_all_devices']:.0f}×)",
        f"- gradient of a {res['gradient']['batch']}-trajectory loss w.r.t. K: "
        f"{res['gradient']['ratio']:.2f}× one forward batch "
        f"({res['gradient']['grad_s'] * 1e3:.1f} ms vs "
        f"{res['gradient']['forward_s'] * 1e3:.1f} ms, "
        f"{res['gradient'].get('mode', 'reverse')} mode)",
        "",
        "| name | batch | steps | rollouts/s | × scipy | final error |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    rs = 1 / b["seconds_per_trajectory"]
    for r in res["rows"]:
        lines.append(
            f"| {r['name']} | {r['batch']} | {r['steps']:.0f} | "
            f"{r['rollouts_per_s']:.1f} | {r['rollouts_per_s'] / rs:.1f} | "
            f"{r['final_error']:.2e} |"
        )
    lines += [
        "",
        "## Step ladder (matched accuracy)",
        "",
        "| RK4 steps | final error |",
        "|---:|---:|",
    ]
    lines += [f"| {r['steps']} | {r['final_error']:.2e} |" for r in res["jax"]["step_ladder"]]
    lines += [
        "",
        "## Where the time goes",
        "",
        "Stripped-down kernels in the rollout's scan structure (RK4, vmap), "
        "ns per RK4 stage per trajectory:",
        "",
        "| kernel | ns / stage / trajectory | fraction of the full rollout |",
        "|---|---:|---:|",
    ]
    for r in res["breakdown"]:
        lines.append(
            f"| {r['kernel']} | {r['ns_per_stage_per_traj']:.2f} | {r['fraction_of_rollout']:.2f} |"
        )
    lines += ["", res.get("notes", "")]
    if "peer_rows" in res:
        lines += [""] + peers.markdown({"rows": res["peer_rows"], **res["peer_details"]})
    path.write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> dict:
    parser = cli.parser("experiments.benchmark", __doc__, quick="smoke run (under about a minute)")
    parser.add_argument("--design", default="h2-sampling", help="design whose gain is used")
    parser.add_argument(
        "--seed", type=cli.nonnegative_int, default=0, help="seed of the initial errors"
    )
    parser.add_argument(
        "--no-peers", action="store_true", help="skip the diffrax / numba rows (the bench extra)"
    )
    cli.add_out_argument(parser)
    args = parser.parse_args(argv)
    designs.get(args.design)  # an unknown name stops here, before any work
    out = cli.out_dir(args.out, model.DEFAULT_PARAMS, overwrite=args.overwrite)
    res = run_benchmark(args.quick, args.design, args.seed, with_peers=not args.no_peers)
    from experiments.common import walk as WALK  # the multi-step rollout's throughput

    res["walking"] = WALK.throughput(
        args.design, args.quick, args.seed, log=print, with_peers=not args.no_peers
    )
    cli.write_json(out / "benchmark.json", res)
    write_markdown(res, out / "benchmark.md")
    WALK.append_throughput_markdown(res["walking"], out / "benchmark.md")
    print(
        f"speedup vs scipy: {res['speedup_vs_scipy']:.0f}×; gradient/forward "
        f"{res['gradient']['ratio']:.2f}; wrote {out / 'benchmark.json'}"
    )
    return res


if __name__ == "__main__":
    cli.run(main)

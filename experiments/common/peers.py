"""The peers a user would pick for the benchmark's closed loop: diffrax and numba (no ``main``).

Every peer integrates the same ODE as ``jaxacro.rollout`` (paper (1) with the tracking law
τ2 = (K(T(x) − ξ_ref(t)) − β(x))/α(x), ξ_ref(t) by cubic Hermite interpolation of the reference
grid, no saturation — the benchmark's case):

* diffrax (``diffeqsolve`` under ``jax.vmap`` and ``jax.jit``, the vector field is
  ``jaxacro.rollout.closed_loop_field``, the same fused kernel as ours, so the rows measure the
  integrator and its overhead): the classical RK4 tableau (a custom ``AbstractERK``) and Tsit5 at
  a fixed step count, Tsit5 with a PID step-size controller;
* numba (``njit``, ``fastmath=False``): one loop over the trajectories with an inner loop over
  the steps (scalar), and the structure-of-arrays order (outer loop over the steps, inner loop
  over the batch, which LLVM vectorises), built for 256-bit and, where the CPU has AVX-512, for
  512-bit vectors (LLVM feature ``-prefer-256-bit``). The trigonometry is the same float64
  polynomial as ``jaxacro.fastmath`` (same coefficients): without it the loop calls libm and
  does not vectorise. The numba builds run in worker processes (the CPU features of a numba
  build are fixed per process), pinned to the same core and driven one call at a time, so the
  timings are interleaved with the in-process ones.

Accuracy: each peer's step count (or tolerance) is the cheapest on its ladder whose worst
final-state error against DOP853 (rtol 1e-12) is not larger than the target (the scipy
baseline's error, the criterion that also fixes our step count).

Operation counts per stage (one evaluation of the vector field): for the numba kernel, the
arithmetic executed by one stage of the same Python source run on a counting scalar; for
the JAX field, the arithmetic equations of its jaxpr (before XLA's simplification).
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import ClassVar

import numpy as np

from jaxacro import fastmath

PEER_NAMES = (
    "diffrax_rk4",
    "diffrax_tsit5_fixed",
    "diffrax_tsit5_adaptive",
    "numba_scalar",
    "numba_soa_256",
    "numba_soa_512",
)
TSIT5_LADDER = (32, 40, 48, 60, 72, 96, 128, 192, 256, 384)
TOL_LADDER = (1e-6, 3e-7, 1e-7, 3e-8, 1e-8, 3e-9, 1e-9, 3e-10, 1e-10)


def available(module: str) -> bool:
    """Whether ``module`` can be imported (the optional ``bench`` extra)."""
    return importlib.util.find_spec(module) is not None


# --------------------------------------------------------------------------------------------
# Pinning


@contextlib.contextmanager
def pinned(cores):
    """Every thread of this process pinned to ``cores`` inside the block (``pin_process``), the
    previous affinity restored after; a no-op where the OS has no affinity call."""
    if not hasattr(os, "sched_setaffinity"):
        yield
        return
    prev = pin_process(cores)
    try:
        yield
    finally:
        pin_process(prev)


def pin_process(cores) -> set:
    """Pins every thread of this process to ``cores``; returns the previous affinity.

    ``os.sched_setaffinity(0, …)`` affects only the calling thread (and threads it starts
    later); XLA's thread pool already exists, so each task in /proc/self/task is pinned.
    """
    prev = os.sched_getaffinity(0)
    cores = set(cores)
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(tid), cores)
        except OSError:  # a thread that ended meanwhile
            pass
    return prev


# --------------------------------------------------------------------------------------------
# The closed loop as plain scalars (shared by the numba kernels and the operation count)


def loop_constants(params, K) -> tuple:
    """(θ1, θ2, θ3, gθ4, gθ5, c, k, K1, K2, K3, K4) as floats (paper (12), u = K e)."""
    from jaxacro.model import theta

    th = theta(params)
    t1, t2, t3 = float(th.theta1), float(th.theta2), float(th.theta3)
    s = t1 + t2
    c = (t2 - t1) / math.sqrt(s * s - 4 * t3**2)
    k = math.sqrt((s - 2 * t3) / (s + 2 * t3))
    g4, g5 = float(th.g * th.theta4), float(th.g * th.theta5)
    return (t1, t2, t3, g4, g5, c, k) + tuple(float(v) for v in np.asarray(K).reshape(4))


def _polynomial(coeffs):
    """p(z) = c0 + z (c1 + z (…)) written out (a straight-line expression, so that the loop
    around it stays innermost and vectorises; a loop over the coefficients would not)."""
    expr = repr(float(coeffs[-1]))
    for c in coeffs[-2::-1]:
        expr = f"{float(c)!r} + z * ({expr})"
    scope = {}
    exec(f"def p(z):\n    return {expr}\n", scope)  # noqa: S102  (coefficients only)
    return scope["p"]


def make_kernels(jit, floor=np.floor, inline=None):
    """The scalar closed-loop kernels, each wrapped by ``jit`` (``numba.njit`` or identity).

    ``floor`` must return a float (``np.floor`` under numba; ``math.floor`` when counting);
    ``inline`` wraps the helpers called inside the loops (default ``jit``; under numba
    ``njit(inline="always")``, so that the loop bodies are straight-line code).
    Returns a dict: sincos, arctan, field, rk4_step, stage_table, rk4_scalar, rk4_soa.
    """
    pi_hi, pi_lo, inv_pi = fastmath._PI_HI, fastmath._PI_LO, 1 / math.pi
    t_mid, t38 = fastmath._ATAN_MID, fastmath._TAN_3PI_8
    pio4, lo = fastmath._PIO4, fastmath._PIO2_LO
    inl = jit if inline is None else inline
    psin = inl(_polynomial(fastmath._SIN_C))
    pcos = inl(_polynomial(fastmath._COS_C))
    patan_p = inl(_polynomial(fastmath._ATAN_P))
    patan_q = inl(_polynomial(fastmath._ATAN_Q))

    @inl
    def sincos(x):
        k = floor(x * inv_pi + 0.5)
        r = (x - k * pi_hi) - k * pi_lo
        r2 = r * r
        sign = 1.0 - 2.0 * (k - 2.0 * floor(0.5 * k))
        return sign * (r + r * r2 * psin(r2)), sign * (1.0 + r2 * pcos(r2))

    @inl
    def arctan(z):
        a = abs(z)
        big = a > t38
        mid = a > t_mid
        num = -1.0 if big else (a - 1.0 if mid else a)
        den = a if big else (a + 1.0 if mid else 1.0)
        off = 2.0 * pio4 if big else (pio4 if mid else 0.0)
        off_lo = lo if big else (0.5 * lo if mid else 0.0)
        t = num / den
        t2 = t * t
        r = off + (t + (t * t2 * patan_p(t2) / patan_q(t2) + off_lo))
        return -r if z < 0 else r

    @inl
    def field(q1, q2, dq1, dq2, x0, x1, x2, x3, cs):
        t1, t2, t3, g4, g5, c, kk, K0, K1, K2, K3 = cs
        s1, c1 = sincos(q1)
        s2, c2 = sincos(q2)
        s12 = s1 * c2 + c1 * s2
        c12 = c1 * c2 - s1 * s2
        d11 = t1 + t2 + 2.0 * t3 * c2
        d12 = t2 + t3 * c2
        inv_det = 1.0 / (d11 * t2 - d12 * d12)
        r1 = g4 * c1 + g5 * c12
        r2 = g5 * c12
        branch = 0.5 * q2 + arctan((kk - 1.0) * s2 / ((1.0 + kk) + (1.0 - kk) * c2))
        xi3 = g4 * s1 + g5 * s12
        e0 = q1 + 0.5 * q2 + c * branch - x0
        e1 = d11 * dq1 + d12 * dq2 - x1
        e2 = xi3 - x2
        e3 = r1 * dq1 + r2 * dq2 - x3
        alpha = (d11 * r2 - d12 * r1) * inv_det
        h = t3 * s2
        f1 = h * (2.0 * dq1 * dq2 + dq2 * dq2) + xi3
        f2 = -h * dq1 * dq1 + g5 * s12
        a1 = (t2 * f1 - d12 * f2) * inv_det
        a2 = (d11 * f2 - d12 * f1) * inv_det
        w12 = dq1 + dq2
        beta = -g4 * s1 * dq1 * dq1 - g5 * s12 * w12 * w12 + r1 * a1 + r2 * a2
        tau = (K0 * e0 + K1 * e1 + K2 * e2 + K3 * e3 - beta) / alpha
        return dq1, dq2, a1 - d12 * inv_det * tau, a2 + d11 * inv_det * tau

    @inl
    def rk4_step(q1, q2, dq1, dq2, xa, xb, xc, h, cs):
        a0, a1, a2, a3 = field(q1, q2, dq1, dq2, xa[0], xa[1], xa[2], xa[3], cs)
        hh = 0.5 * h
        b0, b1, b2, b3 = field(
            q1 + hh * a0, q2 + hh * a1, dq1 + hh * a2, dq2 + hh * a3, xb[0], xb[1], xb[2], xb[3], cs
        )
        c0, c1, c2, c3 = field(
            q1 + hh * b0, q2 + hh * b1, dq1 + hh * b2, dq2 + hh * b3, xb[0], xb[1], xb[2], xb[3], cs
        )
        d0, d1, d2, d3 = field(
            q1 + h * c0, q2 + h * c1, dq1 + h * c2, dq2 + h * c3, xc[0], xc[1], xc[2], xc[3], cs
        )
        w = h / 6.0
        return (
            q1 + w * (a0 + 2.0 * (b0 + c0) + d0),
            q2 + w * (a1 + 2.0 * (b1 + c1) + d1),
            dq1 + w * (a2 + 2.0 * (b2 + c2) + d2),
            dq2 + w * (a3 + 2.0 * (b3 + c3) + d3),
        )

    @jit
    def stage_table(xi, dxi, T, n_steps):
        """ξ_ref at the 2N+1 stage times j T/(2N): cubic Hermite on the reference grid."""
        n = xi.shape[0] - 1
        hr = T / n
        out = np.empty((2 * n_steps + 1, 4))
        for j in range(2 * n_steps + 1):
            t = min(max(j * (T / (2 * n_steps)), 0.0), T)
            i = min(max(int(t / hr), 0), n - 1)
            s = t / hr - i
            s2 = s * s
            s3 = s2 * s
            h00, h10 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s
            h01, h11 = -2 * s3 + 3 * s2, s3 - s2
            for m in range(4):
                out[j, m] = (
                    h00 * xi[i, m]
                    + h10 * hr * dxi[i, m]
                    + h01 * xi[i + 1, m]
                    + h11 * hr * dxi[i + 1, m]
                )
        return out

    @jit
    def rk4_scalar(x0s, xi, dxi, T, n_steps, cs):
        """One trajectory after another: x0s (B, 4) → x(T) (B, 4)."""
        xr = stage_table(xi, dxi, T, n_steps)
        h = T / n_steps
        out = np.empty_like(x0s)
        for b in range(x0s.shape[0]):
            q1, q2, dq1, dq2 = x0s[b, 0], x0s[b, 1], x0s[b, 2], x0s[b, 3]
            for i in range(n_steps):
                xa = (xr[2 * i, 0], xr[2 * i, 1], xr[2 * i, 2], xr[2 * i, 3])
                xb = (xr[2 * i + 1, 0], xr[2 * i + 1, 1], xr[2 * i + 1, 2], xr[2 * i + 1, 3])
                xc = (xr[2 * i + 2, 0], xr[2 * i + 2, 1], xr[2 * i + 2, 2], xr[2 * i + 2, 3])
                q1, q2, dq1, dq2 = rk4_step(q1, q2, dq1, dq2, xa, xb, xc, h, cs)
            out[b, 0], out[b, 1], out[b, 2], out[b, 3] = q1, q2, dq1, dq2
        return out

    @jit
    def rk4_soa(x0s, xi, dxi, T, n_steps, cs):
        """Structure of arrays: every step over the whole batch (the inner loop vectorises)."""
        xr = stage_table(xi, dxi, T, n_steps)
        h = T / n_steps
        B = x0s.shape[0]
        q1 = np.ascontiguousarray(x0s[:, 0])
        q2 = np.ascontiguousarray(x0s[:, 1])
        dq1 = np.ascontiguousarray(x0s[:, 2])
        dq2 = np.ascontiguousarray(x0s[:, 3])
        for i in range(n_steps):
            xa = (xr[2 * i, 0], xr[2 * i, 1], xr[2 * i, 2], xr[2 * i, 3])
            xb = (xr[2 * i + 1, 0], xr[2 * i + 1, 1], xr[2 * i + 1, 2], xr[2 * i + 1, 3])
            xc = (xr[2 * i + 2, 0], xr[2 * i + 2, 1], xr[2 * i + 2, 2], xr[2 * i + 2, 3])
            for b in range(B):
                q1[b], q2[b], dq1[b], dq2[b] = rk4_step(
                    q1[b], q2[b], dq1[b], dq2[b], xa, xb, xc, h, cs
                )
        out = np.empty_like(x0s)
        out[:, 0], out[:, 1], out[:, 2], out[:, 3] = q1, q2, dq1, dq2
        return out

    return dict(
        sincos=sincos,
        arctan=arctan,
        field=field,
        rk4_step=rk4_step,
        stage_table=stage_table,
        rk4_scalar=rk4_scalar,
        rk4_soa=rk4_soa,
    )


def numba_kernels() -> dict:
    """``make_kernels`` compiled by numba: fastmath off; error_model "numpy" (a float division
    by zero gives inf instead of raising: no branch per division, so the loops vectorise)."""
    import numba

    opts = dict(fastmath=False, error_model="numpy")
    return make_kernels(numba.njit(**opts), inline=numba.njit(inline="always", **opts))


class _Counted(float):
    """A float that counts the arithmetic done with it (for the per-stage operation count)."""

    counts: dict = {}

    @classmethod
    def _bump(cls, key):
        cls.counts[key] = cls.counts.get(key, 0) + 1

    def _op(key, fn):  # noqa: N805
        def f(self, other=None):
            _Counted._bump(key)
            return _Counted(fn(float(self), None if other is None else float(other)))

        return f

    __add__ = __radd__ = _op("add", lambda a, b: a + b)
    __sub__ = _op("add", lambda a, b: a - b)
    __rsub__ = _op("add", lambda a, b: b - a)
    __mul__ = __rmul__ = _op("mul", lambda a, b: a * b)
    __truediv__ = _op("div", lambda a, b: a / b)
    __rtruediv__ = _op("div", lambda a, b: b / a)
    __neg__ = _op("other", lambda a, b: -a)
    __abs__ = _op("other", lambda a, b: abs(a))

    def __floor__(self):
        _Counted._bump("other")
        return _Counted(math.floor(float(self)))

    def __gt__(self, other):
        _Counted._bump("other")
        return float(self) > float(other)

    def __lt__(self, other):
        _Counted._bump("other")
        return float(self) < float(other)


def numba_stage_ops(cs, x=(0.3, -0.2, 1.0, -1.5), xr=(0.1, 0.2, 0.3, 0.4)) -> dict:
    """Operations of one evaluation of the numba kernel's field (counted on the Python source):
    {"flops": + − × ÷, "div": ÷, "other": floor, abs, compares, negations}."""
    k = make_kernels(lambda f: f, floor=math.floor)
    _Counted.counts = {}
    k["field"](*(_Counted(v) for v in x), *xr, tuple(cs))
    c = dict(_Counted.counts)
    return {
        "flops": c.get("add", 0) + c.get("mul", 0) + c.get("div", 0),
        "div": c.get("div", 0),
        "other": c.get("other", 0),
    }


_ARITH = {
    "add": "flops",
    "sub": "flops",
    "mul": "flops",
    "div": "div",
    "neg": "other",
    "abs": "other",
    "floor": "other",
    "round": "other",
    "sign": "other",
    "max": "other",
    "min": "other",
    "select_n": "other",
    "lt": "other",
    "gt": "other",
    "le": "other",
    "ge": "other",
    "eq": "other",
    "ne": "other",
    "and": "other",
    "or": "other",
    "not": "other",
    "integer_pow": "flops",
    "sqrt": "div",
    "exp": "other",
}


def jaxpr_ops(jaxpr) -> dict:
    """Arithmetic equations of a (closed) jaxpr, recursing into sub-jaxprs: {"flops" (+ − × ÷,
    integer powers), "div" (÷, √), "other" (selects, compares, floor, …)}."""
    from jax.extend import core as jcore

    out = {"flops": 0, "div": 0, "other": 0}

    def walk(jx):
        for eq in jx.eqns:
            subs = [v for v in eq.params.values() if isinstance(v, (jcore.ClosedJaxpr,))]
            subs += [v for v in eq.params.values() if isinstance(v, jcore.Jaxpr)]
            if subs:
                for s in subs:
                    walk(s.jaxpr if isinstance(s, jcore.ClosedJaxpr) else s)
                continue
            kind = _ARITH.get(eq.primitive.name)
            if kind == "div":
                out["div"] += 1
                out["flops"] += 1
            elif kind is not None:
                out[kind] += 1

    walk(jaxpr.jaxpr)
    return out


# --------------------------------------------------------------------------------------------
# diffrax


def _rk4_solver():
    import diffrax

    rk4_tableau = diffrax.ButcherTableau(
        c=np.array([0.5, 0.5, 1.0]),
        b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
        b_error=np.zeros(4),  # no embedded pair: fixed steps only
        a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
    )

    class RK4(diffrax.AbstractERK):
        """The classical fourth-order Runge–Kutta tableau."""

        tableau: ClassVar[diffrax.ButcherTableau] = rk4_tableau
        interpolation_cls: ClassVar = diffrax.ThirdOrderHermitePolynomialInterpolation.from_k

        def order(self, terms):
            return 4

    return RK4()


def diffrax_solver(params, ref, K, kind: str, max_steps: int = 100_000):
    """A jitted (x0s (B, 4), setting) → (x(T) (B, 4), field evaluations per trajectory (B,)).

    kind: "rk4" (the classical tableau) or "tsit5" with ``setting`` fixed steps, or
    "tsit5_adaptive" with rtol = atol = ``setting`` (PID controller, first step chosen by
    diffrax). The setting is traced, so one compiled program serves a whole ladder.
    """
    import diffrax
    import jax
    import jax.numpy as jnp

    from jaxacro import reference as R
    from jaxacro import rollout as ro

    Kj = jnp.asarray(K, dtype=jnp.float64)
    T = float(ref.T)

    def vf(t, y, args):
        return ro.closed_loop_field(params, y, R.reference_xi(ref, t), Kj)

    term = diffrax.ODETerm(vf)
    if kind not in ("rk4", "tsit5", "tsit5_adaptive"):
        raise ValueError(f"unknown diffrax kind {kind!r}")
    solver = _rk4_solver() if kind == "rk4" else diffrax.Tsit5()
    per_step = 4 if kind == "rk4" else 6  # Tsit5: 7 stages, first same as last

    def one(x0, setting):
        if kind == "tsit5_adaptive":
            ctrl, dt0 = diffrax.PIDController(rtol=setting, atol=setting), None
        else:
            ctrl, dt0 = diffrax.ConstantStepSize(), T / setting
        sol = diffrax.diffeqsolve(
            term,
            solver,
            0.0,
            T,
            dt0,
            x0,
            stepsize_controller=ctrl,
            saveat=diffrax.SaveAt(t1=True),
            max_steps=max_steps,
        )
        return sol.ys[-1], sol.stats["num_steps"] * per_step + 1

    return jax.jit(jax.vmap(one, in_axes=(0, None)))


# --------------------------------------------------------------------------------------------
# numba workers (one per build)


def numba_features_512() -> str | None:
    """The host's CPU features with LLVM's 256-bit preference switched off, or None when the CPU
    has no AVX-512 (then only the 256-bit build exists)."""
    import llvmlite.binding as llvm

    feats = llvm.get_host_cpu_features().flatten()
    if "+avx512f" not in feats.split(","):
        return None
    return feats + ",-prefer-256-bit"


def _numba_worker() -> None:
    """Entry point of a numba worker process: ``argv[1]`` an .npz of inputs, ``argv[2]`` a core.

    Reads one JSON command a line on stdin, answers one JSON line on stdout: {"cmd": "time",
    "kernel": "soa"|"scalar", "batch": B, "n_steps": N} → {"s": seconds}; {"cmd": "final",
    "kernel", "which": "acc"|"batch", "batch", "n_steps"} → {"x": x(T)}; {"cmd": "quit"}.
    Compiles the structure-of-arrays kernel at start (and the scalar one when ``argv[3]`` is
    "scalar"), then says {"ready": true, …, "zmm_lines", "ymm_lines"} (vector registers in the
    generated code of the SoA kernel: which width the build uses).
    """
    data = np.load(sys.argv[1])
    import numba

    k = numba_kernels()
    cs = tuple(float(v) for v in data["cs"])
    xi, dxi, T = data["xi"], data["dxi"], float(data["T"])
    x_all, x_acc = data["x0_all"], data["x0_acc"]
    kern = {"soa": k["rk4_soa"]}
    if len(sys.argv) > 3 and sys.argv[3] == "scalar":
        kern["scalar"] = k["rk4_scalar"]
    for f in kern.values():
        f(x_acc[:2].copy(), xi, dxi, T, 2, cs)
    asm = "\n".join(kern["soa"].inspect_asm().values())
    zmm = sum(1 for line in asm.splitlines() if "zmm" in line)
    ymm = sum(1 for line in asm.splitlines() if "ymm" in line)
    os.sched_setaffinity(0, {int(sys.argv[2])})  # after compiling (which may use any core)
    ready = {
        "ready": True,
        "zmm_lines": zmm,
        "ymm_lines": ymm,
        "cpu_name": numba.config.CPU_NAME or "host",
        "features_override": bool(os.environ.get("NUMBA_CPU_FEATURES")),
    }
    print(json.dumps(ready), flush=True)
    for line in sys.stdin:
        cmd = json.loads(line)
        if cmd["cmd"] == "quit":
            break
        f, n = kern[cmd["kernel"]], int(cmd["n_steps"])
        x0 = x_acc if cmd.get("which") == "acc" else np.ascontiguousarray(x_all[: cmd["batch"]])
        if cmd["cmd"] == "time":
            t0 = time.perf_counter()
            f(x0, xi, dxi, T, n, cs)
            print(json.dumps({"s": time.perf_counter() - t0}), flush=True)
        else:
            print(json.dumps({"x": f(x0, xi, dxi, T, n, cs).tolist()}), flush=True)


class NumbaWorker:
    """A numba build in a worker process (see ``_numba_worker``), pinned to ``core``."""

    def __init__(self, npz: Path, core: int, features: str | None, scalar: bool):
        env = dict(os.environ, NUMBA_NUM_THREADS="1")
        env.pop("NUMBA_CPU_FEATURES", None)
        if features is not None:
            env["NUMBA_CPU_FEATURES"] = features
            import llvmlite.binding as llvm

            env["NUMBA_CPU_NAME"] = llvm.get_host_cpu_name()
        code = "from experiments.common.peers import _numba_worker; _numba_worker()"
        root = str(Path(__file__).resolve().parents[1])
        env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
        self.p = subprocess.Popen(
            [sys.executable, "-c", code, str(npz), str(core), "scalar" if scalar else "soa"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
            cwd=root,
        )
        self.info = None

    def wait_ready(self) -> dict:
        if self.info is None:
            line = self.p.stdout.readline()
            if not line:
                raise RuntimeError("numba worker died while compiling")
            self.info = json.loads(line)
        return self.info

    def ask(self, **cmd) -> dict:
        self.wait_ready()
        self.p.stdin.write(json.dumps(cmd) + "\n")
        self.p.stdin.flush()
        return json.loads(self.p.stdout.readline())

    def close(self) -> None:
        if self.p.poll() is None:
            try:
                self.p.stdin.write('{"cmd": "quit"}\n')
                self.p.stdin.flush()
                self.p.wait(timeout=10)
            except (OSError, subprocess.TimeoutExpired):
                self.p.kill()


# --------------------------------------------------------------------------------------------
# The comparison


def _cheapest(ladder, final_of, target):
    """(setting, error, [(setting, error)…]) for the first ladder setting with error ≤ target."""
    tried = []
    for s in ladder:
        err = final_of(s)
        tried.append((s, err))
        if err <= target:
            return s, err, tried
    return ladder[-1], tried[-1][1], tried


def run_peers(
    params,
    ref,
    K,
    *,
    x0_all: np.ndarray,
    x0_acc: np.ndarray,
    x_tight: np.ndarray,
    target_error: float,
    ours,
    ours_evals: int,
    rk4_ladder,
    batches=(1024,),
    repeats: int = 5,
    log=print,
) -> dict:
    """Times the peers against ``ours`` on one pinned core, interleaved, best of ``repeats``.

    Args:
      params, ref, K: the closed loop (unsaturated).
      x0_all: initial states, at least max(batches) rows; x0_acc: the accuracy set, with
        x_tight its DOP853 (rtol 1e-12) final states.
      target_error: the final-state error each peer's setting must reach.
      ours: x0s (B, 4) numpy → our x(T) (B, 4) (blocked, as numpy).
      ours_evals: our vector-field evaluations per trajectory.
      rk4_ladder: step counts tried for the RK4 peers.
    Returns:
      {"peers": name → {rollouts_per_s, final_error, jaxacro_speedup} at batches[0],
       "rows": one dict per contender and batch, "skipped": [notes], "settings", "pinned_core"}.
    """
    import jax
    import jax.numpy as jnp

    from jaxacro import rollout as ro

    skipped = []
    contenders = {}  # name → (callable x0s → x(T) numpy, evals per trajectory, ops)
    settings = {}
    x_acc_ours = ours(x0_acc)

    def err_of(x):
        return float(np.max(np.abs(np.asarray(x) - x_tight)))

    xr0 = jnp.zeros(4)
    field_ops = jaxpr_ops(
        jax.make_jaxpr(lambda x: ro.closed_loop_field(params, x, xr0, jnp.asarray(K)))(
            jnp.asarray(x0_acc[0])
        )
    )
    cs = loop_constants(params, K)
    # one compiled program per diffrax family: the ladder runs at the first timed batch size
    x_pad = np.concatenate([x0_acc, x0_all[: max(batches[0] - len(x0_acc), 0)]])
    workers, plan, n_rk4 = {}, [], 0
    tmp = tempfile.TemporaryDirectory()
    core = max(os.sched_getaffinity(0))
    prev = None
    try:
        if available("numba"):  # start the workers first: they compile while diffrax does
            npz = Path(tmp.name) / "peers.npz"
            np.savez(
                npz,
                cs=np.array(cs),
                xi=np.asarray(ref.xi),
                dxi=np.asarray(ref.dxi),
                T=float(ref.T),
                x0_all=x0_all[: max(batches)],
                x0_acc=x0_acc,
            )
            workers["256"] = NumbaWorker(npz, core, None, scalar=True)
            feats512 = numba_features_512()
            if feats512 is not None:
                workers["512"] = NumbaWorker(npz, core, feats512, scalar=False)
            else:
                skipped.append("the CPU has no AVX-512: numba_soa_512 skipped")
        else:
            skipped.append("numba not installed (pip install .[bench]): numba rows skipped")
        if available("diffrax"):
            for name, kind, ladder in (
                ("diffrax_rk4", "rk4", rk4_ladder),
                ("diffrax_tsit5_fixed", "tsit5", TSIT5_LADDER),
                ("diffrax_tsit5_adaptive", "tsit5_adaptive", TOL_LADDER),
            ):
                log(f"  {name}: choosing its setting on the ladder ...")

                bound = 100_000 if kind == "tsit5_adaptive" else max(ladder) + 1
                family = diffrax_solver(params, ref, K, kind, max_steps=bound)

                def final_of(s, family=family):  # the accuracy set padded to the batch
                    return err_of(family(jnp.asarray(x_pad), s)[0][: len(x0_acc)])

                s, err, tried = _cheapest(ladder, final_of, target_error)
                key = "tol" if kind == "tsit5_adaptive" else "steps"
                settings[name] = {"setting": {key: s}, "final_error": err, "ladder": tried}

                def run(x0s, fn=family, s=s):
                    x, ev = jax.block_until_ready(fn(jnp.asarray(x0s), s))
                    return np.asarray(x), float(np.mean(np.asarray(ev)))

                contenders[name] = (run, None, field_ops, err)
        else:
            skipped.append("diffrax not installed (pip install .[bench]): diffrax rows skipped")
        if workers:
            for wname, w in workers.items():
                info = w.wait_ready()
                settings[f"numba_{wname}_build"] = info
                log(f"  numba {wname}-bit build ready: {info}")
            w256 = workers["256"]

            def numba_final(n):
                x = w256.ask(cmd="final", kernel="soa", which="acc", n_steps=n)["x"]
                return err_of(np.asarray(x))

            n_rk4, _, tried = _cheapest(rk4_ladder, numba_final, target_error)
            settings["numba"] = {"setting": {"steps": n_rk4}, "ladder": tried}
            nops = numba_stage_ops(cs)
            plan = [("numba_scalar", "256", "scalar"), ("numba_soa_256", "256", "soa")]
            if "512" in workers:
                plan.append(("numba_soa_512", "512", "soa"))
            for name, wname, kern in plan:
                w = workers[wname]
                xa = w.ask(cmd="final", kernel=kern, which="acc", n_steps=n_rk4)["x"]

                def run(x0s, w=w, kern=kern, n=n_rk4):
                    return w.ask(cmd="time", kernel=kern, batch=len(x0s), n_steps=n)["s"]

                contenders[name] = (run, 4 * n_rk4, nops, err_of(np.asarray(xa)))

        # interleaved, best of `repeats`, same batches for everyone (ours included)
        best = {(c, B): math.inf for c in ["jaxacro", *contenders] for B in batches}
        evals = {}
        agree = {}
        for B in batches:
            x0s = np.ascontiguousarray(x0_all[:B])
            x_ref_ours = ours(x0s)[:64]  # (compiles at this batch)
            for name, (run, _, _, _) in contenders.items():
                if name.startswith("diffrax"):
                    x, ev = run(x0s)  # compile at this batch
                    evals[name] = ev
                    agree[name] = float(np.max(np.abs(x[:64] - x_ref_ours)))
                else:
                    run(x0s)
            for name, wname, kern in plan:
                x = workers[wname].ask(cmd="final", kernel=kern, batch=64, n_steps=n_rk4)["x"]
                agree[name] = float(np.max(np.abs(np.asarray(x) - x_ref_ours)))
        prev = pin_process({core})
        log(f"  timing on core {core}: best of {repeats}, interleaved ...")
        for _ in range(repeats):
            for B in batches:
                x0s = np.ascontiguousarray(x0_all[:B])
                t0 = time.perf_counter()
                ours(x0s)
                best[("jaxacro", B)] = min(best[("jaxacro", B)], time.perf_counter() - t0)
                for name, (run, _, _, _) in contenders.items():
                    if name.startswith("numba"):
                        t = run(x0s)
                    else:
                        t0 = time.perf_counter()
                        run(x0s)
                        t = time.perf_counter() - t0
                    best[(name, B)] = min(best[(name, B)], t)
    finally:
        if prev is not None:
            pin_process(prev)
        for w in workers.values():
            w.close()
        tmp.cleanup()

    rows = []
    ours_err = err_of(x_acc_ours)
    for B in batches:
        t_ours = best[("jaxacro", B)]
        rows.append(
            {
                "name": "jaxacro",
                "batch": B,
                "rollouts_per_s": B / t_ours,
                "final_error": ours_err,
                "evals_per_trajectory": ours_evals,
                "ns_per_stage": t_ours / (B * ours_evals) * 1e9,
                "ops_per_stage": field_ops,
                "jaxacro_speedup": 1.0,
            }
        )
        for name, (_, ev, ops, err) in contenders.items():
            t = best[(name, B)]
            ev = evals.get(name, ev)
            row = {
                "name": name,
                "batch": B,
                "rollouts_per_s": B / t,
                "final_error": err,
                "evals_per_trajectory": ev,
                "ns_per_stage": t / (B * ev) * 1e9,
                "ops_per_stage": ops,
                "jaxacro_speedup": (B / t_ours) / (B / t),
            }
            if name in agree:
                row["max_diff_vs_jaxacro"] = agree[name]
            rows.append(row)
    B0 = batches[0]
    peers = {
        r["name"]: {k: r[k] for k in ("rollouts_per_s", "final_error", "jaxacro_speedup")}
        for r in rows
        if r["batch"] == B0 and r["name"] != "jaxacro"
    }
    for note in skipped:
        log(f"  note: {note}")
    return {
        "peers": peers,
        "rows": rows,
        "skipped": skipped,
        "settings": settings,
        "pinned_core": core,
        "repeats": repeats,
        "target_error": target_error,
    }


def markdown(res: dict) -> list[str]:
    """The peer table of ``run_peers``'s result, as markdown lines."""
    lines = [
        "## Peers on the same closed loop (one pinned core, interleaved, best of "
        f"{res['repeats']})",
        "",
        f"Pinned to core {res['pinned_core']}; every setting is the cheapest on its ladder whose "
        f"final-state error (vs DOP853 rtol 1e-12) is at most {res['target_error']:.2e}. "
        "Operations per stage: flops (+ − × ÷) / of which ÷; numba counted on the kernel's "
        "source, JAX from the field's jaxpr (before XLA simplifies it).",
        "",
        "| name | batch | rollouts/s | jaxacro speedup | final error | max diff vs jaxacro | "
        "evals / traj | ns / stage | flops / ÷ per stage |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in res["rows"]:
        ops = r["ops_per_stage"]
        diff = r.get("max_diff_vs_jaxacro")
        lines.append(
            f"| {r['name']} | {r['batch']} | {r['rollouts_per_s']:.0f} | "
            f"{r['jaxacro_speedup']:.2f} | {r['final_error']:.2e} | "
            f"{'—' if diff is None else f'{diff:.1e}'} | {r['evals_per_trajectory']:.0f} | "
            f"{r['ns_per_stage']:.1f} | {ops['flops']} / {ops['div']} |"
        )
    for name, st in res["settings"].items():
        if "setting" in st:
            lines.append(f"- {name}: {st['setting']}")
        else:
            lines.append(f"- {name} build: {st}")
    lines += [f"- note: {n}" for n in res["skipped"]]
    return lines + [""]

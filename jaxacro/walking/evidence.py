"""Evidence about a region of post-impact errors on the real walker: a probabilistic certificate
and falsification by gradient (SPEC §14; docs/cycle.md §5–§6).

A region is R = {e : eᵀPe ≤ 1} of post-impact state errors e = x⁺ − x_ref(0) (x = (q1, q2, dq1,
dq2), the gait's post-impact state x* = x_ref(0)); sR = {eᵀPe ≤ s²} is R scaled by s. A start
*walks* when the saturated walker (``walking.walk_batch``, ±u_max, the nominal plant) completes
every one of n_steps steps with no flag and ‖x⁺_N − x*‖₂ ≤ WALK_TOL·‖x⁺_0 − x*‖₂ — the walk
study's definition, ``walking.sweep.walks`` (one WALK_TOL, ``walking.sweep``).

- :func:`probabilistic_certificate`: n i.i.d. starts uniform in sR plus n_boundary on its
  boundary, walked n_steps; if none of the n fails, with confidence 1 − β the probability that
  a uniform start in sR fails is below ε = ln(1/β)/n; with k failures, below the Clopper–Pearson
  upper bound. A failing start (interior or boundary) shrinks s below its level √(eᵀPe) and a
  fresh sample is drawn, until none fails (or max_rounds).
- :func:`falsify`: projected gradient ascent (optax Adam) over starts in sR on a smooth failure
  measure after k steps (:func:`failure_measure`), from n_starts starts, plus random starts as
  a baseline; the highest-scoring starts are then walked n_steps: any that does not walk
  falsifies the claim.

The δ-box radius of a region is the largest r with e = (0, 0, dq1* δ1, dq2* δ2) in sR for every
|δ|∞ ≤ r (the Monte-Carlo's starts x⁺_0 = (q*, dq*·(1 + δ))).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .. import gradient
from ..errors import InputError
from ..satcert import box_radius
from . import hybrid as wk
from .gait import Gait
from .sweep import walk_errors, walks

__all__ = [
    "N_PER_STEP",
    "CHUNK",
    "GRAD_MODE",
    "delta_map",
    "radius_delta",
    "sample_ellipsoid",
    "walk_success",
    "clopper_pearson_upper",
    "epsilon",
    "ProbabilisticCertificate",
    "probabilistic_certificate",
    "failure_measure",
    "measure_and_grad",
    "Falsification",
    "falsify",
]

N_PER_STEP = 128  # RK4 steps per T of the walks (the walk study's)
CHUNK = 256  # starts per compiled walk_batch call (the last chunk is padded)
GRAD_MODE = "forward"  # the walk's reverse-mode gradient is NaN today (docs/walking.md §10)
FLAG_PENALTY = 10.0  # added to the failure measure when the k-step walk flags or stops
S_REF = 0.05  # |s(q)| below it is penalised in the failure measure (walking's s_min is 1e-3)
TD_REF = 0.25  # touchdown-time deviation |t_c − T|/T above it is penalised


def _metric(P) -> np.ndarray:
    P = np.asarray(P, dtype=np.float64)
    if P.shape != (4, 4) or not np.all(np.isfinite(P)):
        raise InputError(f"P must be a finite 4×4 matrix, got shape {P.shape}")
    P = 0.5 * (P + P.T)
    if not np.min(np.linalg.eigvalsh(P)) > 0:
        raise InputError("P must be positive definite (R = {eᵀPe ≤ 1} bounded)")
    return P


def delta_map(g: Gait) -> np.ndarray:
    """Jx (4, 2): e = x⁺_0 − x* = Jx δ for x⁺_0 = (q*, dq*·(1 + δ)), Jx = [0; 0; diag(dq*)]."""
    x0 = np.asarray(g.x0, dtype=np.float64)
    return np.vstack([np.zeros((2, 2)), np.diag(x0[2:])])


def radius_delta(g: Gait, P, scale: float = 1.0) -> float:
    """The δ-box radius of sR: s · (largest r with Jx·[−r, r]² ⊂ R)."""
    return float(scale) * box_radius(_metric(P), delta_map(g))


def sample_ellipsoid(P, n: int, seed, boundary: bool = False) -> np.ndarray:
    """n i.i.d. points uniform in R = {eᵀPe ≤ 1} (or, with ``boundary``, on ∂R as the image of
    the uniform measure on the unit sphere), shape (n, 4): e = L⁻ᵀu, P = LLᵀ, u uniform in the
    unit ball (z/‖z‖ · U^{1/4}, z normal, U uniform) or on the sphere (z/‖z‖)."""
    P = _metric(P)
    rng = np.random.default_rng(seed)
    z = rng.standard_normal((int(n), 4))
    u = z / np.linalg.norm(z, axis=1, keepdims=True)
    if not boundary:
        u = u * rng.uniform(size=(int(n), 1)) ** 0.25
    L = np.linalg.cholesky(P)
    return np.linalg.solve(L.T, u.T).T


@functools.lru_cache(maxsize=8)
def _walker(n_steps: int, n_per_step: int):
    cfg = wk.WalkConfig(n_per_step=int(n_per_step), max_steps=int(n_steps))

    @jax.jit
    def run(g, K, x0s, u_max):
        r = wk.walk_batch(g, K, x0s, u_max, cfg)
        err = walk_errors(g, r.x_plus)
        ok = walks(r.steps_survived, err, n_steps)  # completed steps carry no flag
        return ok, r.steps_survived, err[:, -1] / err[:, 0]

    return run


def walk_success(
    g: Gait, K, x0s, u_max: float, n_steps: int, n_per_step: int = N_PER_STEP, chunk: int = CHUNK
) -> np.ndarray:
    """Whether each start walks (bool (B,)): n_steps completed, no flag, and ‖x⁺_N − x*‖₂ ≤
    WALK_TOL‖x⁺_0 − x*‖₂, by ``walking.walk_batch`` at ±u_max in chunks of ``chunk`` starts."""
    x0s = np.asarray(x0s, dtype=np.float64).reshape(-1, 4)
    run = _walker(int(n_steps), int(n_per_step))
    Kj = jnp.asarray(K, dtype=g.x0.dtype)
    out = []
    for i in range(0, x0s.shape[0], chunk):
        blk = x0s[i : i + chunk]
        pad = np.concatenate([blk, np.broadcast_to(blk[-1], (chunk - blk.shape[0], 4))])
        ok, _, _ = run(g, Kj, jnp.asarray(pad), float(u_max))
        out.append(np.asarray(ok)[: blk.shape[0]])
    return np.concatenate(out) if out else np.zeros(0, bool)


def clopper_pearson_upper(k: int, n: int, beta: float) -> float:
    """The one-sided Clopper–Pearson upper bound at confidence 1 − β on a failure probability
    after k failures in n i.i.d. trials: the p with P(Bin(n, p) ≤ k) = β, i.e. the (1 − β)
    quantile of Beta(k + 1, n − k) (1 when k = n)."""
    if not (0 < beta < 1) or not (0 <= k <= n) or n < 1:
        raise InputError(f"need 0 < beta < 1 and 0 ≤ k ≤ n, n ≥ 1; got k={k}, n={n}, beta={beta}")
    if k == n:
        return 1.0
    import scipy.stats  # here: scipy.stats costs seconds, and `import jaxacro` imports this module

    return float(scipy.stats.beta.ppf(1.0 - beta, k + 1, n - k))


def epsilon(k: int, n: int, beta: float) -> float:
    """SPEC §14: ln(1/β)/n when no trial failed (k = 0), else :func:`clopper_pearson_upper`."""
    if k == 0:
        if not (0 < beta < 1) or n < 1:
            raise InputError(f"need 0 < beta < 1 and n ≥ 1; got n={n}, beta={beta}")
        return math.log(1.0 / beta) / n
    return clopper_pearson_upper(k, n, beta)


class ProbabilisticCertificate(NamedTuple):
    """A probabilistic certificate of sR (SPEC §14).

    Fields: P (4, 4) the region's metric (state errors); scale s; radius_delta (of sR); n,
    n_boundary, n_steps; failures (of the n interior starts, last round); boundary_failures;
    epsilon (failure probability bound at confidence 1 − β); beta; rounds: (scale, failures,
    boundary_failures) per round; seed; u_max.
    """

    P: np.ndarray
    scale: float
    radius_delta: float
    n: int
    n_boundary: int
    n_steps: int
    failures: int
    boundary_failures: int
    epsilon: float
    beta: float
    rounds: tuple
    seed: int
    u_max: float

    def to_json(self) -> dict:
        """The contract's ``probabilistic`` record (issue 23)."""
        return {
            "P": self.P.tolist(),
            "scale": self.scale,
            "radius_delta": self.radius_delta,
            "n": self.n,
            "n_boundary": self.n_boundary,
            "n_steps": self.n_steps,
            "failures": self.failures,
            "epsilon": self.epsilon,
            "beta": self.beta,
        }


def _levels(P, e) -> np.ndarray:
    return np.sqrt(np.einsum("bi,ij,bj->b", e, P, e))


def probabilistic_certificate(
    g: Gait,
    K,
    P,
    u_max: float,
    *,
    n: int = 10000,
    n_boundary: int = 2000,
    n_steps: int = 50,
    beta: float = 1e-6,
    seed: int = 0,
    n_per_step: int = N_PER_STEP,
    max_rounds: int = 8,
    shrink: float = 0.95,
    walk: Callable | None = None,
) -> ProbabilisticCertificate:
    """Sample sR, walk, shrink s until no start fails (SPEC §14; docs/cycle.md §5).

    Round r draws n starts uniform in sR and n_boundary on ∂(sR) (:func:`sample_ellipsoid`,
    seed + r), x⁺_0 = x* + e, and walks them (``walk(g, K, x0s, u_max, n_steps)`` → bool (B,),
    default :func:`walk_success`). If any fails, s ← shrink · min over the failing starts of
    √(eᵀPe) (every failing start falls outside the new region) and the next round draws afresh;
    the certificate is the first round with no failure (or the last round, with its failures and
    the Clopper–Pearson ε). ε counts the n interior starts only (the boundary ones are not
    uniform in sR).

    Args:
      g: the gait; K: (4,) gain; P: (4, 4) R in state errors; u_max [Nm]; n, n_boundary, n_steps,
      beta: the sample sizes, steps and confidence; seed; n_per_step: RK4 steps per T;
      max_rounds: sampling rounds at most; shrink in (0, 1); walk: the walker (see above).
    Returns:
      :class:`ProbabilisticCertificate`.
    """
    P = _metric(P)
    if not (0 < shrink < 1):
        raise InputError(f"shrink must be in (0, 1), got {shrink!r}")
    if not (int(n) >= 1 and int(n_boundary) >= 0 and int(n_steps) >= 1 and int(max_rounds) >= 1):
        raise InputError(
            f"need n ≥ 1, n_boundary ≥ 0, n_steps ≥ 1, max_rounds ≥ 1; got {n}, {n_boundary}, "
            f"{n_steps}, {max_rounds}"
        )
    if walk is None:
        walk = functools.partial(walk_success, n_per_step=n_per_step)
    x0 = np.asarray(g.x0, dtype=np.float64)
    s, rounds = 1.0, []
    for r in range(int(max_rounds)):
        e = np.concatenate(
            [
                s * sample_ellipsoid(P, n, (seed, r, 0)),
                s * sample_ellipsoid(P, n_boundary, (seed, r, 1), boundary=True),
            ]
        )
        ok = np.asarray(walk(g, K, x0 + e, u_max, n_steps), dtype=bool)
        k_in, k_bd = int(np.sum(~ok[:n])), int(np.sum(~ok[n:]))
        rounds.append((s, k_in, k_bd))
        if k_in + k_bd == 0 or r == max_rounds - 1:
            break
        s = shrink * float(np.min(_levels(P, e[~ok])))
    s, k_in, k_bd = rounds[-1]
    return ProbabilisticCertificate(
        P=P,
        scale=float(s),
        radius_delta=radius_delta(g, P, s),
        n=int(n),
        n_boundary=int(n_boundary),
        n_steps=int(n_steps),
        failures=k_in,
        boundary_failures=k_bd,
        epsilon=epsilon(k_in, int(n), float(beta)),
        beta=float(beta),
        rounds=tuple(rounds),
        seed=int(seed),
        u_max=float(u_max),
    )


# --- falsification ----------------------------------------------------------------------------


def failure_measure(g: Gait, K, P, u_max, e0, lam, k_steps: int, n_per_step: int = N_PER_STEP):
    """The smooth failure measure m(e0) of a start x⁺_0 = x* + e0 after k steps (jax scalar):

        m = log(V(e_k)/V(e_0)) − 2k log λ  +  FLAG_PENALTY·[a flag, or fewer than k steps]
            + Σ_n softplus((|t_c,n − T|/T − TD_REF)/0.05)  +  softplus((S_REF − min |s(q)|)/0.01),

    V(e) = eᵀPe; m > 0 violates V(e_k) ≤ λ^{2k} V(e_0); a fall or a flag scores high, and so do a
    touchdown far from T and a walk near the singularity s(q) = 0 (min over the RK4 nodes).
    """
    cfg = wk.WalkConfig(n_per_step=int(n_per_step), max_steps=int(k_steps), record_nodes=True)
    r = wk.walk(g, K, g.x0 + e0, u_max, cfg)
    ek = r.x_plus[-1] - g.x0
    tiny = 1e-300
    m = jnp.log(ek @ P @ ek + tiny) - jnp.log(e0 @ P @ e0 + tiny) - 2 * k_steps * jnp.log(lam)
    flagged = jnp.any(jnp.stack(r.flags) >= 0) | (r.steps_survived < k_steps)
    dev = jnp.abs(r.t_touchdown - g.T) / g.T
    td = jnp.sum(jnp.where(r.completed, jax.nn.softplus((dev - TD_REF) / 0.05), 0.0))
    s_min = jnp.min(jnp.where(r.nodes.active, r.nodes.abs_s, jnp.inf))
    sing = jax.nn.softplus((S_REF - jnp.minimum(s_min, 1.0)) / 0.01)
    return m + FLAG_PENALTY * flagged + td + sing


@functools.lru_cache(maxsize=8)
def _measure_fns(k_steps: int, n_per_step: int, mode: str):
    def f(z, g, K, Lt, P, u_max, lam):
        return failure_measure(g, K, P, u_max, Lt @ z, lam, k_steps, n_per_step)

    vg = gradient.value_and_grad(f, mode=mode)
    batch = jax.jit(jax.vmap(vg, in_axes=(0, None, None, None, None, None, None)))
    value = jax.jit(jax.vmap(f, in_axes=(0, None, None, None, None, None, None)))
    return batch, value


def _args(g: Gait, K, P, u_max, lam, scale):
    """The traced arguments of the measure: (g, K, Lt = s·L⁻ᵀ, P, u_max, λ)."""
    P = _metric(P)
    Lt = float(scale) * np.linalg.inv(np.linalg.cholesky(P).T)
    K = jnp.asarray(K, dtype=g.x0.dtype)
    return g, K, jnp.asarray(Lt), jnp.asarray(P), float(u_max), float(lam)


def measure_and_grad(
    g: Gait,
    K,
    P,
    u_max,
    z,
    lam,
    k_steps: int,
    n_per_step: int = N_PER_STEP,
    scale: float = 1.0,
    mode: str = GRAD_MODE,
):
    """(m, ∂m/∂z) for starts e0 = s·L⁻ᵀz (P = LLᵀ, |z| ≤ 1 ⇔ e0 ∈ sR), z (B, 4): the one place
    the falsification differentiates the walk (``gradient.value_and_grad``, mode ``mode``:
    forward today, 4 tangents; reverse once the walk's reverse pass is NaN-free)."""
    batch, _ = _measure_fns(int(k_steps), int(n_per_step), mode)
    m, gz = batch(jnp.asarray(z), *_args(g, K, P, u_max, lam, scale))
    return np.asarray(m), np.asarray(gz)


def _measure(g, K, P, u_max, z, lam, k_steps, n_per_step, scale) -> np.ndarray:
    """m at starts z (B, 4), no gradient (B = 0: empty)."""
    z = np.asarray(z, dtype=np.float64).reshape(-1, 4)
    if z.shape[0] == 0:
        return np.zeros(0)
    _, value = _measure_fns(int(k_steps), int(n_per_step), GRAD_MODE)
    return np.asarray(value(jnp.asarray(z), *_args(g, K, P, u_max, lam, scale)))


class Falsification(NamedTuple):
    """The outcome of :func:`falsify` (SPEC §14).

    Fields: n_starts, iterations, k_steps; against: the claims tested (names); found_failure:
    some start of sR does not walk n_steps; worst_start (4,): the post-impact state x⁺_0 of the
    first failing start found, else of the start with the largest measure; worst_margin: its
    failure measure (> 0 where V(e_k) ≤ λ^{2k}V(e_0) is violated); best_gradient, best_random:
    the largest measure of the gradient search and of the random baseline; n_validated, failures:
    how many of the best starts were walked n_steps and how many did not walk; scale; n_steps.
    """

    n_starts: int
    iterations: int
    k_steps: int
    against: tuple
    found_failure: bool
    worst_start: np.ndarray
    worst_margin: float
    best_gradient: float
    best_random: float
    n_validated: int
    failures: int
    scale: float
    n_steps: int

    def to_json(self) -> dict:
        """The contract's ``falsification`` record (issue 23)."""
        return {
            "n_starts": self.n_starts,
            "iterations": self.iterations,
            "against": list(self.against),
            "found_failure": self.found_failure,
            "worst_start": [float(v) for v in self.worst_start],
            "worst_margin": self.worst_margin,
        }


def _project(z):
    return z / np.maximum(1.0, np.linalg.norm(z, axis=1, keepdims=True))


def falsify(
    g: Gait,
    K,
    P,
    u_max: float,
    *,
    n_starts: int = 256,
    iterations: int = 20,
    k_steps: int = 3,
    seed: int = 0,
    scale: float = 1.0,
    lam: float = 0.9,
    lr: float = 0.05,
    n_random: int | None = None,
    n_validate: int = 64,
    n_steps: int = 50,
    n_per_step: int = N_PER_STEP,
    against: Sequence[str] = ("walks", "contraction"),
    walk: Callable | None = None,
) -> Falsification:
    """Search sR for a start that does not walk (SPEC §14; docs/cycle.md §6).

    z (n_starts, 4) uniform in the unit ball (e0 = s·L⁻ᵀz); ``iterations`` steps of projected
    gradient ascent on :func:`failure_measure` (optax Adam, learning rate lr; z ← z/max(1, ‖z‖)
    after each step), the gradient by :func:`measure_and_grad`; the random baseline evaluates
    the measure at n_random fresh starts (default 4·n_starts, half on the boundary). The
    n_validate starts with the largest measure (from both, and every iterate's best) are walked
    n_steps (``walk`` as in :func:`probabilistic_certificate`): a start that does not walk is a
    found failure.

    Returns:
      :class:`Falsification`.
    """
    P = _metric(P)
    if walk is None:
        walk = functools.partial(walk_success, n_per_step=n_per_step)
    rng = np.random.default_rng(seed)
    z = rng.standard_normal((int(n_starts), 4))
    z = z / np.linalg.norm(z, axis=1, keepdims=True) * rng.uniform(size=(int(n_starts), 1)) ** 0.25
    opt = optax.adam(lr)
    state = opt.init(jnp.asarray(z))
    cand_z, cand_m = [], []
    for _ in range(int(iterations)):
        m, gz = measure_and_grad(g, K, P, u_max, z, lam, k_steps, n_per_step, scale)
        gz = np.where(np.isfinite(gz), gz, 0.0)
        cand_z.append(z.copy())
        cand_m.append(np.where(np.isfinite(m), m, np.inf))
        upd, state = opt.update(jnp.asarray(-gz), state)  # ascent
        z = _project(np.asarray(z + np.asarray(upd)))
    m = _measure(g, K, P, u_max, z, lam, k_steps, n_per_step, scale)
    cand_z.append(z.copy())
    cand_m.append(np.where(np.isfinite(m), m, np.inf))
    grad_z, grad_m = np.concatenate(cand_z), np.concatenate(cand_m)
    nr = 4 * int(n_starts) if n_random is None else int(n_random)
    zr = np.concatenate(
        [
            sample_ellipsoid(np.eye(4), nr - nr // 2, (seed, 1)),
            sample_ellipsoid(np.eye(4), nr // 2, (seed, 2), boundary=True),
        ]
    )
    mr = _measure(g, K, P, u_max, zr, lam, k_steps, n_per_step, scale)
    mr = np.where(np.isfinite(mr), mr, np.inf)
    all_z, all_m = np.concatenate([grad_z, zr]), np.concatenate([grad_m, mr])
    top = np.argsort(-all_m, kind="stable")[: int(n_validate)]
    Lt = float(scale) * np.linalg.inv(np.linalg.cholesky(P).T)
    x0 = np.asarray(g.x0, dtype=np.float64)
    starts = x0 + all_z[top] @ Lt.T
    ok = np.ones(0, bool)
    if top.size:
        ok = np.asarray(walk(g, K, starts, u_max, n_steps), dtype=bool)
    found = bool(np.any(~ok))
    i = int(np.flatnonzero(~ok)[0]) if found else 0
    return Falsification(
        n_starts=int(n_starts),
        iterations=int(iterations),
        k_steps=int(k_steps),
        against=tuple(against),
        found_failure=found,
        worst_start=starts[i] if top.size else x0,
        worst_margin=float(all_m[top[i]]) if top.size else float("nan"),
        best_gradient=float(np.max(grad_m)) if grad_m.size else float("nan"),
        best_random=float(np.max(mr)) if mr.size else float("nan"),
        n_validated=int(top.size),
        failures=int(np.sum(~ok)),
        scale=float(scale),
        n_steps=int(n_steps),
    )

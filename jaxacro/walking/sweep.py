"""The walking study's sweep in the library: starts from δ, perturbed walkers, the multi-step
driver in compiled chunks, the Monte-Carlo sweep over processes, and the one definition of a walk
that walks (docs/walking.md §9).

Conventions (those of ``python -m experiments.walk`` and its walk.json):

  initial state from δ (2,): x0 = (q_ref(0), dq_ref(0)·(1 + δ)), the gait's post-impact state
    with relative velocity errors (:func:`initial_states`);
  error at impact n: ‖x⁺ₙ − x_ref(0)‖₂, n = 0 the initial state (:func:`walk_errors`);
  walks: all N steps completed and err_N ≤ WALK_TOL · err_0 (:func:`walks`); a completed step
    has no flag (a flag ends the walk, ``walking.hybrid``), so a walk that walks has none.

The headline Monte-Carlo in a few calls (README):

    g = solve_gait(n_steps=256); K = gain on g's μ(t)
    res = walk_sweep(g, K, montecarlo.draw(n, seed, dq_span=0.2).delta_dq, 10.0, 30, 128, 256)
    stats, ok = mc_statistics(g, res, 30)   # stats["walk_rate"]
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .. import distributed as dist
from .. import validate as V
from .gait import Gait
from .hybrid import Flags, WalkConfig, walk_batch
from .walker import Walker

__all__ = [
    "WALK_TOL",
    "CHUNK_STEPS",
    "PLANT_FIELDS",
    "initial_states",
    "perturbed_plants",
    "walk_many",
    "walk_errors",
    "walks",
    "first_flag",
    "mc_statistics",
    "walk_sweep",
]

WALK_TOL = 1e-3  # walks: err_N ≤ WALK_TOL · err_0 (the one tolerance of every walking check)
CHUNK_STEPS = 10  # steps per compiled multi-step rollout; longer runs chain these
PLANT_FIELDS = ("m", "l", "b", "I_c", "m_H")  # the fields a perturbed walker scales (g is not)


def initial_states(g: Gait, deltas) -> np.ndarray:
    """x0 = (q_ref(0), dq_ref(0)·(1 + δ)) for each δ of ``deltas`` (2,) or (B, 2), shape (B, 4)."""
    V.instance("g", g, Gait, "a gait.Gait (gait.solve_gait)")
    x0 = np.asarray(g.x0)
    d = np.asarray(V.array("deltas", deltas), dtype=float).reshape(-1, 2)
    return np.concatenate([np.broadcast_to(x0[:2], d.shape), x0[2:] * (1 + d)], axis=1)


def perturbed_plants(w: Walker, rel) -> Walker:
    """One Walker with leaves of shape (B,): (m, l, b, I_c, m_H) · (1 + rel), rel (B, 5) (the
    ``plants`` of ``walking.walk_batch``; g is not perturbed)."""
    V.instance("w", w, Walker)
    rel = np.asarray(V.batch("rel", rel, last=len(PLANT_FIELDS)))
    vals = {f: getattr(w, f) * (1.0 + rel[:, i]) for i, f in enumerate(PLANT_FIELDS)}
    return Walker(**vals, g=np.full(rel.shape[0], w.g))


def walk_many(
    g, K, x0s, u_max, n_steps: int, n_per_step: int, plants=None, step_min=None, method="rk4"
) -> dict:
    """``walking.walk_batch`` over n_steps steps, chained in compiled chunks of CHUNK_STEPS,
    with the guard's step_min [m] (None: the gait's default), ±u_max (None: unsaturated), the
    integrator ``WalkConfig.method`` and, if given, one perturbed plant per start
    (:func:`perturbed_plants`).

    Returns numpy arrays: x_plus (B, n+1, 4), peak_tau (B, n), t_touchdown (B, n),
    scuff (B, n), landing_depth (B, n), completed (B, n), steps_survived (B,), flags (B, 5)
    (step or −1).
    """
    n_steps = V.count("n_steps", n_steps)
    cfg = WalkConfig(n_per_step=n_per_step, max_steps=CHUNK_STEPS, step_min=step_min, method=method)
    x = jnp.asarray(x0s)
    B = x.shape[0]
    alive = np.ones(B, bool)
    flags = np.full((B, 5), -1, dtype=int)
    xs, peaks, tcs, oks, scuffs, lands = [np.asarray(x0s)[:, None]], [], [], [], [], []
    u = None if u_max is None else float(u_max)
    for c in range(-(-n_steps // CHUNK_STEPS)):
        r = walk_batch(g, jnp.asarray(K), x, u, cfg, plants)
        ok = np.asarray(r.completed) & alive[:, None]
        f = np.stack([np.asarray(v) for v in r.flags], axis=1)
        new = alive[:, None] & (f >= 0) & (flags < 0)
        flags = np.where(new, f + c * CHUNK_STEPS, flags)
        xs.append(np.where(alive[:, None, None], np.asarray(r.x_plus[:, 1:]), xs[-1][:, -1:]))
        peaks.append(np.where(alive[:, None], np.asarray(r.peak_tau), 0.0))
        tcs.append(np.where(ok, np.asarray(r.t_touchdown), 0.0))
        scuffs.append(np.where(alive[:, None], np.asarray(r.scuff), 0.0))
        lands.append(np.where(ok, np.asarray(r.landing_depth), 0.0))
        oks.append(ok)
        alive = alive & ok.all(axis=1)
        x = jnp.asarray(xs[-1][:, -1])
    ok = np.concatenate(oks, axis=1)[:, :n_steps]
    return {
        "x_plus": np.concatenate(xs, axis=1)[:, : n_steps + 1],
        "peak_tau": np.concatenate(peaks, axis=1)[:, :n_steps],
        "t_touchdown": np.concatenate(tcs, axis=1)[:, :n_steps],
        "scuff": np.concatenate(scuffs, axis=1)[:, :n_steps],
        "landing_depth": np.concatenate(lands, axis=1)[:, :n_steps],
        "completed": ok,
        "steps_survived": ok.sum(axis=1),
        "flags": np.where(flags < n_steps, flags, -1),  # the last chunk may run past N
    }


def walk_errors(g: Gait, x_plus):
    """‖x⁺ₙ − x_ref(0)‖₂ for every recorded n, shape (..., n+1) (numpy, or jax under jit)."""
    if isinstance(x_plus, jax.Array):
        x0 = jnp.reshape(g.x0, (1,) * (x_plus.ndim - 1) + (4,))  # explicit rank (jax checks)
        return jnp.linalg.norm(x_plus - x0, axis=-1)
    return np.linalg.norm(np.asarray(x_plus) - np.asarray(g.x0), axis=-1)


def walks(steps_survived, errors, n_steps: int):
    """Whether each trajectory walks: all n_steps steps completed and
    err_N ≤ WALK_TOL · err_0 (``errors`` of :func:`walk_errors`, (..., ≥ n_steps + 1)); bool.

    The one definition of the walking checks (``walking.certify.walk_check``,
    ``walking.evidence``, ``experiments.walk``). Works on numpy and on traced JAX arrays.
    """
    return (steps_survived == n_steps) & (errors[..., n_steps] <= WALK_TOL * errors[..., 0])


def first_flag(flags) -> str:
    """The name of the flag that tripped first (the earliest step; ties in ``Flags`` order),
    or "ok"."""
    f = np.asarray(flags)
    if not np.any(f >= 0):
        return "ok"
    return Flags._fields[int(np.argmin(np.where(f >= 0, f, np.iinfo(np.int64).max)))]


def mc_statistics(g: Gait, res: dict, n_steps: int) -> tuple[dict, np.ndarray]:
    """(stats, walks) of a :func:`walk_many` result: walk_rate, steps_hist (counts of 0 … N steps
    survived), and the median and 95th percentile over the trajectories that walk of their peak
    |τ| over the N steps (None when none walks: the torque of a falling walker says nothing
    about what walking takes); walks (B,) bool, :func:`walks`."""
    s = res["steps_survived"]
    ok = walks(s, walk_errors(g, res["x_plus"]), n_steps)
    peak = res["peak_tau"].max(axis=1)[ok]
    return {
        "walk_rate": float(np.mean(ok)),
        "steps_hist": np.bincount(s, minlength=n_steps + 1).tolist(),
        "peak_tau_median": float(np.median(peak)) if peak.size else None,
        "peak_tau_p95": float(np.percentile(peak, 95)) if peak.size else None,
    }, ok


def walk_sweep(
    g: Gait, K, deltas, u_max, n_steps: int, n_per_step: int, chunk: int, rel=None, step_min=None
) -> dict:
    """The Monte-Carlo sweep: :func:`walk_many` from :func:`initial_states` of ``deltas``
    (B, 2), with :func:`perturbed_plants` of ``rel`` (B, 5) if given, in fixed-size chunks of
    ``chunk`` starts (the last one padded): one compiled shape.

    The rows are split over all processes (``jaxacro.distributed.map_sharded``, docs/
    distributed.md §1): each process walks its block in the same chunks; the merged per-start
    outcomes, on every process, are those of one process (floats to rounding). Returns the
    :func:`walk_many` arrays of all B starts.
    """
    chunk = V.count("chunk", chunk)
    x0s = initial_states(g, deltas)
    if rel is not None:
        rel = np.asarray(V.batch("rel", rel, last=len(PLANT_FIELDS)))

    def block(rows):
        parts = []
        for s0 in range(0, rows.size, chunk):
            idx = rows[np.arange(s0, s0 + chunk) % rows.size]
            plants = None if rel is None else perturbed_plants(g.walker, rel[idx])
            parts.append(walk_many(g, K, x0s[idx], u_max, n_steps, n_per_step, plants, step_min))
        return {k: np.concatenate([p[k] for p in parts])[: rows.size] for k in parts[0]}

    return dist.map_sharded(block, x0s.shape[0])

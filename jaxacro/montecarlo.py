"""Batched Monte-Carlo robustness sweeps of the tracking closed loop; docs/method.md (the rollout).

For one gain K and one saturation level: N initial errors (relative velocity errors δ, as in the
paper's test case dq(0) = dq_ref(0)·(1 + δ), optionally absolute position errors) and optionally
N perturbed plants (masses, lengths and inertias off by up to ±PCT% while the controller keeps the
nominal model) are drawn up front from one seed, integrated by the vmapped rollout in chunks of a
fixed size (the last chunk padded, so one compiled program serves the whole sweep), and reduced
to per-trajectory outcomes at once: memory is O(chunk · n_steps), independent of N.

Success: ``jaxacro.rollout.tracks``, the package's one criterion — no failure flag (singular /
nonfinite / fell, see ``jaxacro.rollout.Flags``) and the state error at the end of the step is at
most the initial one,

    ‖x(T) − x_ref(T)‖∞ ≤ ρ ‖x(0) − x_ref(0)‖∞ + tol,     ρ = ``rollout.RHO`` = 1,

with the absolute floor tol = ``DEFAULT_TOL`` = 1e-6, which only matters when x(0) = x_ref(0)
(then the integration error, ~1e-9, must stay below it). The contraction ‖e(T)‖₂ / ‖e(0)‖₂ of
the error in the linearising coordinates is reported alongside.

Public API:
  ``Sample``, ``draw``            the random inputs of a sweep (numpy, deterministic per seed)
  ``initial_states``              x0 of each sample, shape (N, 4)
  ``perturbed_params``            the plants of a sample as one batched ``Params`` (leaves (N,))
  ``Outcome``, ``evaluate``       per-trajectory results of one (K, u_max) sweep, chunked
  ``Stats``, ``statistics``       the summary statistics reported per design and level
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import rollout as ro
from . import validate as V
from .errors import InputError
from .model import Params, theta
from .reference import Reference, reference_state

__all__ = [
    "DEFAULT_TOL",
    "PERTURBED_FIELDS",
    "Sample",
    "draw",
    "initial_states",
    "perturbed_params",
    "Outcome",
    "evaluate",
    "Stats",
    "statistics",
]

DEFAULT_TOL = 1e-6
PERTURBED_FIELDS = ("m1", "m2", "l1", "l2", "I1", "I2")  # g is not perturbed


class Sample(NamedTuple):
    """The random inputs of a sweep of N trajectories (numpy arrays).

    delta_dq: relative velocity errors δ, dq(0) = dq_ref(0)·(1 + δ), shape (N, 2).
    delta_q:  absolute position errors [rad], q(0) = q_ref(0) + δq, shape (N, 2).
    plant_rel: relative perturbations of (m1, m2, l1, l2, I1, I2), shape (N, 6).
    """

    delta_dq: np.ndarray
    delta_q: np.ndarray
    plant_rel: np.ndarray

    @property
    def n(self) -> int:
        return int(self.delta_dq.shape[0])


def draw(
    n: int, seed: int, dq_span: float = 0.2, q_span: float = 0.0, mismatch: float = 0.0
) -> Sample:
    """Draws a ``Sample``: δ ~ U(±dq_span), δq ~ U(±q_span) [rad], plant ~ U(±mismatch).

    All three arrays are always drawn, in this order, from ``numpy.random.default_rng(seed)``
    (standard uniforms scaled by the spans), so the velocity errors of a seed do not depend on
    whether position errors or mismatch are switched on, nor on any chunking.

    Args:
      n: number of trajectories (≥ 1).
      seed: integer seed.
      dq_span: half-width of the relative velocity errors (0.2 = ±20%).
      q_span: half-width of the position errors [rad].
      mismatch: half-width of the relative plant perturbation (0.05 = ±5%); must be < 0.5.
    """
    n = V.count("n (the number of trajectories)", n)
    dq_span = V.number("dq_span (velocity-error span)", dq_span, nonneg=True)
    q_span = V.number("q_span (position-error span)", q_span, nonneg=True)
    below = "a finite number in [0, 0.5) (below 50%)"
    mismatch = V.number("mismatch", mismatch, lo=0.0, hi=0.5, open_hi=True, what=below)
    seed = V.count("seed (results are reproducible)", seed, lo=0)
    rng = np.random.default_rng(seed)
    u_dq = rng.uniform(-1.0, 1.0, size=(n, 2))
    u_q = rng.uniform(-1.0, 1.0, size=(n, 2))
    u_p = rng.uniform(-1.0, 1.0, size=(n, len(PERTURBED_FIELDS)))
    return Sample(dq_span * u_dq, q_span * u_q, mismatch * u_p)


def initial_states(ref: Reference, sample: Sample) -> np.ndarray:
    """x0 = (q_ref(0) + δq, dq_ref(0)·(1 + δ)), shape (N, 4)."""
    V.instance("ref", ref, Reference)
    V.instance("sample", sample, Sample, "a montecarlo.Sample (montecarlo.draw)")
    x_ref0 = np.asarray(ref.x[0])
    q = x_ref0[:2] + sample.delta_q
    dq = x_ref0[2:] * (1.0 + sample.delta_dq)
    return np.concatenate([q, dq], axis=1)


def perturbed_params(nominal: Params, plant_rel: np.ndarray) -> Params:
    """The N perturbed plants p_j = nominal_j · (1 + rel_j) as one ``Params`` with (N,) leaves.

    Only the simulated plant is perturbed; the controller keeps the nominal model (which must
    satisfy Lemma 2.1's θ1 > θ3, θ2 > θ3). A perturbed plant need not: at the default
    parameters θ2 − θ3 = m2 l2 (l2 − l1) + I2 is only 8% of θ2, so a few percent on l1 and l2
    can flip its sign. It only has to be a physical Acrobot, D(q) ≻ 0 for every q, i.e.
    θ1 θ2 > θ3² (true for positive masses, lengths and inertias); ValueError otherwise.
    """
    V.instance("nominal", nominal, Params)
    rel = np.asarray(V.batch("plant_rel", plant_rel, len(PERTURBED_FIELDS)))
    n = rel.shape[0]
    vals = {
        f: float(getattr(nominal, f)) * (1.0 + rel[:, i]) for i, f in enumerate(PERTURBED_FIELDS)
    }
    vals["g"] = np.full(n, float(nominal.g))
    p = Params(**vals)  # array leaves: not validated by the constructor, so check here
    th = theta(p)
    bad = ~((th.theta1 * th.theta2 > th.theta3**2) & (rel > -1).all(axis=1))
    if bad.any():
        raise InputError(f"{int(bad.sum())} perturbed plant(s) are not physical (D(q) ⊁ 0)")
    return p


class Outcome(NamedTuple):
    """Per-trajectory results of one sweep (numpy arrays, shape (N,) unless stated).

    peak_tau:     max |τ2| over the nodes [Nm] (the applied, saturated torque).
    final_error:  ‖x(T) − x_ref(T)‖∞.
    x0_error:     ‖x(0) − x_ref(0)‖∞.
    e0, e_final:  ‖ξ(x(0)) − ξ_ref(0)‖₂ and ‖ξ(x(T)) − ξ_ref(T)‖₂.
    sat_fraction: fraction of the nodes at which |τ2| = u_max (0 without saturation).
    singular, nonfinite, fell: the rollout's flags (bool).
    success:      ``rollout.tracks``: no flag and final_error ≤ ρ x0_error + tol (bool).
    """

    peak_tau: np.ndarray
    final_error: np.ndarray
    x0_error: np.ndarray
    e0: np.ndarray
    e_final: np.ndarray
    sat_fraction: np.ndarray
    singular: np.ndarray
    nonfinite: np.ndarray
    fell: np.ndarray
    success: np.ndarray


def _chunk_summary(traj: ro.Trajectory, x_ref_0, x_ref_T, u_max):
    """Reduces a batch of trajectories to the per-trajectory fields of ``Outcome``."""
    abs_tau = jnp.abs(traj.tau)
    peak = jnp.max(abs_tau, axis=-1)
    fin = jnp.max(jnp.abs(traj.x[:, -1] - x_ref_T[None]), axis=-1)
    ini = jnp.max(jnp.abs(traj.x[:, 0] - x_ref_0[None]), axis=-1)
    e0 = jnp.linalg.norm(traj.e[:, 0], axis=-1)
    ef = jnp.linalg.norm(traj.e[:, -1], axis=-1)
    if u_max is None:
        sat = jnp.zeros_like(peak)
    else:
        sat = jnp.mean((abs_tau >= u_max * (1 - 1e-12)).astype(jnp.float64), axis=-1)
    f = traj.flags
    return peak, fin, ini, e0, ef, sat, f.singular, f.nonfinite, f.fell


def evaluate(
    plant: Params,
    ref: Reference,
    K,
    sample: Sample,
    *,
    u_max: float | None = None,
    cfg: ro.RolloutConfig = ro.MONTE_CARLO,
    chunk: int = 1024,
    rho: float = ro.RHO,
    tol: float = DEFAULT_TOL,
    progress: Callable[[int, int], None] | None = None,
) -> Outcome:
    """Runs the sweep of ``sample`` for gain K at saturation u_max, chunk by chunk.

    Args:
      plant: the nominal model (the controller's; also the plant when the sample has no
        mismatch, i.e. all ``plant_rel`` are 0).
      ref: the reference step (of the nominal model).
      K: gain, shape (4,).
      sample: from ``draw``.
      u_max: saturation level [Nm] or None.
      cfg: the rollout's settings (default ``rollout.MONTE_CARLO``: 2048 RK4 steps, saturation
        switches located, which costs about 3× under vmap).
      chunk: trajectories per compiled batch (memory is O(chunk · n_steps)).
      rho, tol: of the success criterion ``rollout.tracks``.
      progress: called as progress(done, total) after each chunk.
    Returns:
      ``Outcome`` with arrays of shape (N,).
    """
    V.instance("plant", plant, Params)
    V.instance("ref", ref, Reference)
    V.instance("sample", sample, Sample, "a montecarlo.Sample (montecarlo.draw)")
    V.instance("cfg", cfg, ro.RolloutConfig)
    K = V.vector("K", K, 4)
    u_max = V.number("u_max", u_max, positive=True, none=True)
    chunk = V.count("chunk", chunk)
    rho, tol = V.number("rho", rho, nonneg=True), V.number("tol", tol, nonneg=True)
    if progress is not None and not callable(progress):
        raise InputError(f"progress must be callable or None, got {V.show(progress)}")
    N = sample.n
    x0 = initial_states(ref, sample)
    mismatch = bool(np.any(sample.plant_rel != 0))
    plants = perturbed_params(plant, sample.plant_rel) if mismatch else None
    x_ref_0 = reference_state(ref, 0.0)
    x_ref_T = reference_state(ref, ref.T)
    opts = dict(cfg=cfg, u_max=u_max)
    K = jnp.asarray(K, dtype=jnp.float64)
    c = min(chunk, N)
    parts = []
    for start in range(0, N, c):
        idx = np.arange(start, start + c)
        idx = np.minimum(idx, N - 1)  # pad the last chunk by repeating its last sample
        if mismatch:
            pl = jax.tree.map(lambda v: jnp.asarray(v[idx]), plants)
            traj = ro.rollout_batch(
                pl, ref, K, jnp.asarray(x0[idx]), ctrl=plant, batch_plant=True, **opts
            )
        else:
            traj = ro.rollout_batch(plant, ref, K, jnp.asarray(x0[idx]), **opts)
        out = _chunk_summary(traj, x_ref_0, x_ref_T, u_max)
        m = min(c, N - start)
        parts.append([np.asarray(v)[:m] for v in out])
        del traj
        if progress is not None:
            progress(start + m, N)
    peak, fin, ini, e0, ef, sat, sg, nf, fl = (np.concatenate(p) for p in zip(*parts))
    success = np.asarray(ro.tracks(sg | nf | fl, fin, ini, rho, tol))
    return Outcome(
        peak_tau=peak,
        final_error=fin,
        x0_error=ini,
        e0=e0,
        e_final=ef,
        sat_fraction=sat,
        singular=sg,
        nonfinite=nf,
        fell=fl,
        success=success,
    )


class Stats(NamedTuple):
    """Summary statistics of an ``Outcome`` (plain floats; distributions as dicts).

    n: trajectories; success_rate: fraction successful; flagged: fraction with any flag, and
    per flag in ``flags``; peak_tau, final_error, sat_fraction: {mean, p50, p95, max} over the
    trajectories without a flag (NaN if there are none); error_ratio: the same for
    ‖e(T)‖₂ / ‖e(0)‖₂ over flag-free trajectories with e(0) ≠ 0.
    """

    n: int
    success_rate: float
    flagged: float
    flags: dict
    peak_tau: dict
    final_error: dict
    sat_fraction: dict
    error_ratio: dict


def _dist(v: np.ndarray) -> dict:
    if v.size == 0:
        return {k: math.nan for k in ("mean", "p50", "p95", "max")}
    return {
        "mean": float(np.mean(v)),
        "p50": float(np.percentile(v, 50)),
        "p95": float(np.percentile(v, 95)),
        "max": float(np.max(v)),
    }


def statistics(o: Outcome) -> Stats:
    """The reported statistics of one sweep."""
    V.instance("o", o, Outcome, "a montecarlo.Outcome (montecarlo.evaluate)")
    failed = o.singular | o.nonfinite | o.fell
    ok = ~failed
    nz = ok & (o.e0 > 0)
    return Stats(
        n=int(o.success.size),
        success_rate=float(np.mean(o.success)),
        flagged=float(np.mean(failed)),
        flags={
            "singular": float(np.mean(o.singular)),
            "nonfinite": float(np.mean(o.nonfinite)),
            "fell": float(np.mean(o.fell)),
        },
        peak_tau=_dist(o.peak_tau[ok]),
        final_error=_dist(o.final_error[ok]),
        sat_fraction=_dist(o.sat_fraction[ok]),
        error_ratio=_dist(o.e_final[nz] / o.e0[nz]),
    )


def progress_printer(label: str, stream=None) -> Callable[[int, int], None]:
    """A ``progress`` callback printing one self-overwriting line (label, done/total, rate)."""
    stream = sys.stderr if stream is None else stream
    t0 = time.perf_counter()

    def show(done: int, total: int) -> None:
        dt = time.perf_counter() - t0
        end = "\n" if done >= total else "\r"
        stream.write(f"  {label}: {done}/{total} ({done / max(dt, 1e-9):.0f} rollouts/s){end}")
        stream.flush()

    return show

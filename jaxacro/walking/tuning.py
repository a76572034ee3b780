"""Gains tuned on walks that stay certified: the walking objectives of
:func:`jaxacro.refine.refine`.

Both are minimised over the gain by refine's projected Adam, every iterate mapped back onto the
LMIs that certified the start and re-checked by the projector's independent ``certify``; they
differ in what they walk and what they count.

**The walking refinement** (docs/walking.md §10, :func:`walk_loss`,
:func:`walking_objective`): the smooth peak torque over the first k steps of the multi-step
rollout (:func:`jaxacro.walking.hybrid.walk_batch`) plus the error after them; the training data
are post-impact starts (B, 4).

**Gains tuned for the robustness scorecard** (docs/robustness.md §4, :func:`robust_loss`,
:func:`robust_objective`, :func:`tune`): a smooth surrogate of the scorecard's failures
(SPEC §13).

* **Training cases** (:class:`Cases`): post-impact starts x⁺₀ (B, 4) and one
  :class:`~jaxacro.walking.disturbances.Disturbance` per start (leading axis B), drawn once with
  the *training* seed (common random numbers: every iterate walks the same draws; the scorecard
  that evaluates the result uses other seeds).
* **Loss** (:func:`robust_loss`): the disturbed sampled walk (``sampled.walk_sampled_batch``)
  over k steps, then, with ρ_bn = ‖x⁺_bn − x*‖² / (c ‖x*‖)² (c the scorecard's on-cycle
  tolerance, so ρ = 1 on its boundary) and p = ``fail_penalty``,

      φ_bn = p tanh(ρ_bn / p)  if step n of case b was completed,  p  otherwise,
      L = mean_{b, n=1…k} φ_bn / p  +  w_tau · smax_{b,n completed}(τ̂_bn; temp) / tau_scale,

  τ̂_bn the peak |applied τ| of step n. The first term is a soft fraction of steps lost (not
  survived, or off the cycle), in [0, 1]; the second the smooth peak torque. With a
  per-criterion guard (cases with ``group`` and ``ref``, :func:`guard_reference`) the loss adds
  w_guard Σ_c max(0, F_c − F_c⁰), F_c the first term over the cases of criterion c and F_c⁰ its
  value at the start gain: a criterion whose few cases would be traded for the many of others
  costs as much as it loses.

**Gradient** (both): the walks' loops over RK4 steps are ``lax.while_loop``s, which reverse
mode cannot differentiate; forward mode over the 4 gain entries (4 tangents in one primal
pass, ``gradient.value_and_grad(..., "forward")``) can. The variables are θ with
K = K₀ ⊙ (1 + θ); the result is the certified iterate with the lowest training loss (the start
included).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import refine
from .. import validate as V
from ..errors import InputError
from . import sampled
from .disturbances import Disturbance
from .gait import Gait
from .hybrid import WalkConfig, walk_batch

__all__ = [
    "WalkLossConfig",
    "walk_loss",
    "walking_objective",
    "Cases",
    "RobustLossConfig",
    "RobustAux",
    "robust_loss",
    "group_fail",
    "guard_reference",
    "training_cases",
    "robust_objective",
    "TUNE",
    "tune",
]


# ----------------------------------------------------------------------------------------------
# The walking objective (docs/walking.md §10)


class WalkLossConfig(NamedTuple):
    """Settings of :func:`walk_loss` (hashable: closed over by the jitted step).

    loss: the weights shared with the single-step loss (temp, tau_scale, w_track, fail_penalty,
      tau_cap, eps; the barrier and n_steps are not used).
    walk: the multi-step rollout; ``walk.max_steps`` is k, the steps in the loss;
      ``record_nodes`` must be True.
    u_max: the torque limit of the training rollouts [Nm] (None: unsaturated).
    """

    loss: refine.LossConfig = refine.LossConfig(w_track=1.0, fail_penalty=10.0)
    walk: WalkConfig = WalkConfig(n_per_step=128, max_steps=4, record_nodes=True)
    u_max: float | None = None


def walk_loss(K, plant, g, x0s, cfg: WalkLossConfig):
    """Smooth peak torque over the first k steps plus the error after them (docs/walking.md §10).

        L = smax_{b, n<k, j}(c·tanh(|τ_bnj|/c); temp) / tau_scale + w_track · mean_b r_b,

    j the RK4 nodes of step n of trajectory b, r_b = p·tanh(ρ_b/p) with
    ρ_b = (‖x⁺_k − x_ref(0)‖ / ‖x⁺_0 − x_ref(0)‖)² for a trajectory that completes the k steps
    (≈ ρ_b when small, never worse than a fall), and the constant p = fail_penalty for one that
    does not. The smooth max runs over the nodes of the completed steps only: the torques of a step
    that ends in a failure carry no meaning for walking (and spike near s(q) = 0).

    Args:
      K: gain (4,); plant: the simulated :class:`~jaxacro.walking.walker.Walker` (the
        controller uses ``g.walker``); g: the :class:`~jaxacro.walking.gait.Gait`; x0s:
        post-impact initial states (B, 4).
      cfg: :class:`WalkLossConfig`.
    Returns:
      (L, :class:`jaxacro.refine.LossAux`); min_s: the smallest |s(q)| on the completed steps'
      nodes.
    """
    V.instance("cfg", cfg, WalkLossConfig)
    lc, k = cfg.loss, cfg.walk.max_steps
    if not cfg.walk.record_nodes:
        raise InputError("walk_loss needs WalkConfig(record_nodes=True)")
    r = walk_batch(g, K, x0s, cfg.u_max, cfg.walk, plant)
    on = r.nodes.active & r.completed[..., None]  # (B, k, M+1)
    a = jnp.sqrt(r.nodes.tau**2 + lc.eps**2)
    a = lc.tau_cap * jnp.tanh(a / lc.tau_cap)
    peak_s = refine.smooth_max(a, lc.temp, where=on)
    walked = r.completed[:, -1]
    e0 = jnp.sum((r.x_plus[:, 0] - g.x0[None]) ** 2, axis=-1)
    ek = jnp.sum((r.x_plus[:, k] - g.x0[None]) ** 2, axis=-1)
    ratio = ek / jnp.maximum(e0, 1e-12)
    rho = jnp.where(walked, lc.fail_penalty * jnp.tanh(ratio / lc.fail_penalty), lc.fail_penalty)
    track = jnp.mean(rho)
    value = peak_s / lc.tau_scale + lc.w_track * track
    peaks = jnp.max(jnp.abs(r.nodes.tau) * on, axis=(1, 2))
    min_s = jnp.min(jnp.where(on, r.nodes.abs_s, jnp.inf))
    failed = jnp.mean((~walked).astype(jnp.float64))
    aux = refine.LossAux(
        peak_smooth=peak_s,
        peak_max=jnp.max(peaks),
        peak_mean=jnp.mean(peaks),
        track=track,
        failed=failed,
        min_s=min_s,
    )
    return value, aux


def walking_objective(walker, gait: Gait, cfg: WalkLossConfig = WalkLossConfig()):
    """:func:`walk_loss` over the first k steps of ``gait`` walked by ``walker`` (the simulated
    walker; the controller uses ``gait.walker``), in forward mode: a
    :class:`jaxacro.refine.Objective` whose training data are post-impact starts (B, 4)."""
    V.instance("cfg", cfg, WalkLossConfig)
    return refine.Objective(plant=walker, ref=gait, cfg=cfg, loss_fn=walk_loss, forward_mode=True)


# ----------------------------------------------------------------------------------------------
# The robustness objective (docs/robustness.md §4)


class Cases(NamedTuple):
    """The training cases: starts x0s (B, 4) and their disturbances d (every leaf with a
    leading axis B, one record per start); for the per-criterion guard of :func:`robust_loss`
    (docs/robustness.md §4) group (B,) int32, the criterion of each case in 0 … G − 1, and ref
    (G,), each criterion's soft fail at the start gain (:func:`guard_reference`); None: no
    guard."""

    x0s: jax.Array
    d: Disturbance
    group: jax.Array | None = None
    ref: jax.Array | None = None


class RobustLossConfig(NamedTuple):
    """Settings of :func:`robust_loss` (hashable: closed over by the jitted step).

    u_max: torque limit of the command [Nm]; step_min: the guard's step_min [m].
    on_cycle: c, the on-cycle tolerance as a fraction of ‖x*‖ (ρ = 1 on its boundary).
    walk: the sampled walk's static config; ``walk.max_steps`` is k, the steps in the loss.
    fail_penalty: p, the cost of a step not survived (and the cap of p tanh(ρ/p)).
    w_tau: weight of the smooth peak torque; temp: its temperature [Nm]; tau_scale [Nm].
    w_guard: weight of the per-criterion guard Σ_c max(0, F_c − F_c⁰) (used where the cases
      have ``group`` and ``ref``).
    """

    u_max: float = 10.0
    step_min: float = 0.0
    on_cycle: float = 0.05
    walk: sampled.SampledConfig = sampled.SampledConfig(max_steps=6)
    fail_penalty: float = 4.0
    w_tau: float = 0.1
    temp: float = 0.5
    tau_scale: float = 10.0
    w_guard: float = 1.0


class RobustAux(NamedTuple):
    """Diagnostics of one loss evaluation (scalars): fail (the soft fraction of steps lost, the
    first term), peak_smooth [Nm], survived (mean steps survived, of k), walked (share of cases
    that complete the k steps), on_cycle (share that walked and end within c ‖x*‖), guard (the
    per-criterion guard Σ_c max(0, F_c − F_c⁰), 0 without one), worst (max_c F_c − F_c⁰, the
    largest per-criterion regression of the soft fail; 0 without a guard)."""

    fail: jax.Array
    peak_smooth: jax.Array
    survived: jax.Array
    walked: jax.Array
    on_cycle: jax.Array
    guard: jax.Array
    worst: jax.Array


def group_fail(phi_b, group, n_groups: int):
    """F_c: the mean of the per-case soft fail phi_b (B,) over the cases of each criterion c
    (group (B,) in 0 … n_groups − 1), shape (n_groups,)."""
    tot = jax.ops.segment_sum(phi_b, group, num_segments=n_groups)
    cnt = jax.ops.segment_sum(jnp.ones_like(phi_b), group, num_segments=n_groups)
    return tot / jnp.maximum(cnt, 1.0)


def _walk_fail(K, g: Gait, cases: Cases, cfg: RobustLossConfig):
    """The disturbed walks of the cases, ρ_bn (B, k) and each case's soft fraction of steps
    lost, mean_n φ_bn / p (B,)."""
    r = sampled.walk_sampled_batch(g, K, cases.x0s, cases.d, cfg.u_max, cfg.step_min, cfg.walk)
    tol2 = (cfg.on_cycle**2) * jnp.sum(g.x0**2)
    rho = jnp.sum((r.x_plus[:, 1:] - g.x0[None, None]) ** 2, axis=-1) / tol2  # (B, k)
    p = cfg.fail_penalty
    phi = jnp.where(r.completed, p * jnp.tanh(rho / p), p)
    return r, rho, jnp.mean(phi, axis=1) / p


def robust_loss(K, g: Gait, cases: Cases, cfg: RobustLossConfig):
    """The smooth scorecard surrogate (module docstring; docs/robustness.md §4).

    Args:
      K: gain (4,); g: the gait (its walker is the controller's model, each case's plant is in
        its disturbance); cases: :class:`Cases`; cfg: :class:`RobustLossConfig`.
    Returns:
      (L, :class:`RobustAux`).
    """
    r, rho, phi_b = _walk_fail(K, g, cases, cfg)
    fail = jnp.mean(phi_b)
    on = r.completed
    peak = refine.smooth_max(jnp.where(on, r.peak_tau, 0.0), cfg.temp, on.astype(jnp.float64))
    peak = jnp.where(jnp.any(on), peak, 0.0)
    value = fail + cfg.w_tau * peak / cfg.tau_scale
    guard = worst = jnp.float64(0.0)
    if cases.group is not None and cases.ref is not None:
        excess = group_fail(phi_b, cases.group, cases.ref.shape[0]) - cases.ref
        guard, worst = jnp.sum(jnp.maximum(excess, 0.0)), jnp.max(excess)
        value = value + cfg.w_guard * guard
    walked = r.completed[:, -1]
    aux = RobustAux(
        fail=fail,
        peak_smooth=peak,
        survived=jnp.mean(r.steps_survived.astype(jnp.float64)),
        walked=jnp.mean(walked.astype(jnp.float64)),
        on_cycle=jnp.mean((walked & (rho[:, -1] <= 1.0)).astype(jnp.float64)),
        guard=guard,
        worst=worst,
    )
    return value, aux


def guard_reference(K0, g: Gait, cases: Cases, cfg: RobustLossConfig) -> Cases:
    """``cases`` with ref = F_c⁰, each criterion's soft fail at the start gain K0 (the
    reference of the per-criterion guard; ``cases.group`` must be set; G = max(group) + 1)."""
    V.instance("cases", cases, Cases)
    if cases.group is None:
        raise InputError("guard_reference needs cases.group (the criterion of each case)")
    n_groups = int(np.max(np.asarray(cases.group))) + 1
    _, _, phi_b = _walk_fail(jnp.asarray(K0, jnp.float64), g, cases, cfg)
    ref = group_fail(phi_b, jnp.asarray(cases.group), n_groups)
    return cases._replace(ref=ref)


def _robust_loss_fn(K, plant, g, cases, cfg):
    """:func:`robust_loss` in :func:`jaxacro.refine.refine`'s loss signature (every case's plant
    is in its disturbance, so ``plant`` is None)."""
    del plant
    return robust_loss(K, g, cases, cfg)


def training_cases(cases) -> Cases:
    """The training data of :func:`robust_objective`, validated: :class:`Cases`."""
    V.instance("cases", cases, Cases)
    V.batch("cases.x0s", cases.x0s)
    return cases


def robust_objective(g: Gait, cfg: RobustLossConfig = RobustLossConfig()):
    """:func:`robust_loss` on ``g`` in forward mode: a :class:`jaxacro.refine.Objective` whose
    training data are :class:`Cases` (reverse mode cannot pass the walk's ``while_loop``;
    ``jax.jacfwd`` pushes the 4 gain tangents through it in one primal pass)."""
    V.instance("cfg", cfg, RobustLossConfig)
    return refine.Objective(
        plant=None,
        ref=g,
        cfg=cfg,
        loss_fn=_robust_loss_fn,
        forward_mode=True,
        data=training_cases,
    )


TUNE = refine.RefineConfig(steps=8, lr=0.02, clip=1.0, print_every=1)
"""The settings of :func:`tune`: 8 projected-Adam iterations, learning rate 0.02 in θ, clip 1."""


def tune(
    g: Gait,
    start,
    cases: Cases,
    projector,
    loss_cfg: RobustLossConfig = RobustLossConfig(),
    cfg: refine.RefineConfig = TUNE,
    log: Callable[[str], None] | None = None,
) -> refine.RefineResult:
    """Projected Adam on :func:`robust_loss` from the certified start (docs/robustness.md §4):
    :func:`jaxacro.refine.refine` with :func:`robust_objective`.

    Each iteration: loss and forward-mode gradient at the current (certified) iterate, an Adam
    step in θ, ``projector.project`` of the target, ``projector.certify`` (independent, numpy)
    of the answer; a failed SDP or an uncertified answer is refused (the iterate stays). Returns
    the certified iterate with the lowest training loss; its history's ``aux`` are
    :class:`RobustAux`.

    Args:
      g: the gait; start: the start's LMI solution (an ``lmi.LMIResult`` or (Q0, Y0));
      cases: :class:`Cases` (training draws); projector: built from the same start
        (``projection.Projector`` or ``projection.ActiveSetProjector``); loss_cfg, cfg: settings;
      log: printer (None: silent).
    Raises:
      InputError: bad arguments, or a start that is not certified by ``projector``.
    """
    objective = robust_objective(g, loss_cfg)
    return refine.refine(start, cases, projector, objective=objective, cfg=cfg, log=log)

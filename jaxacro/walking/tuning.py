"""Gains tuned for the robustness scorecard that stay certified (docs/robustness.md §4).

A smooth surrogate of the scorecard's failures (SPEC §13) is minimised over the gain by
projected Adam, every iterate mapped back onto the LMIs that certified the start:

* **Training cases** (:class:`Cases`): post-impact starts x⁺₀ (B, 4) and one
  :class:`~jaxacro.disturbances.Disturbance` per start (leading axis B), drawn once with the
  *training* seed (common random numbers: every iterate walks the same draws; the scorecard that
  evaluates the result uses other seeds).
* **Loss** (:func:`robust_loss`): the disturbed sampled walk (``sampled.walk_sampled_batch``)
  over k steps, then, with ρ_bn = ‖x⁺_bn − x*‖² / (c ‖x*‖)² (c the scorecard's on-cycle
  tolerance, so ρ = 1 on its boundary) and p = ``fail_penalty``,

      φ_bn = p tanh(ρ_bn / p)  if step n of case b was completed,  p  otherwise,
      L = mean_{b, n=1…k} φ_bn / p  +  w_tau · smax_{b,n completed}(τ̂_bn; temp) / tau_scale,

  τ̂_bn the peak |applied τ| of step n. The first term is a soft fraction of steps lost (not
  survived, or off the cycle), in [0, 1]; the second the smooth peak torque.
* **Gradient**: the walk's loop over RK4 steps is a ``lax.while_loop``, which reverse mode
  cannot differentiate; ``jax.jacfwd`` over the 4 gain entries (4 tangents in one primal pass,
  ``gradient.value_and_grad(..., "forward")``) can.
* **Map back**: the variables are θ with K = K₀ ⊙ (1 + θ); after every Adam step the target is
  projected by the projector built from the start (``lmi.Projector`` or
  ``activeset.ActiveSetProjector``: the hull LMIs of the start's design with decay rate γ, as
  the walking refinement) and checked by its independent ``certify`` (numpy); an iterate the
  projection cannot certify is refused and the last certified one kept. The result is the
  certified iterate with the lowest training loss (the start included).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .. import gradient
from .. import validate as V
from ..errors import InputError, LMIError
from . import sampled
from .disturbances import Disturbance
from .gait import Gait

__all__ = [
    "Cases",
    "RobustLossConfig",
    "RobustAux",
    "robust_loss",
    "TuneConfig",
    "TuneStep",
    "TuneResult",
    "loss_and_grad",
    "adam",
    "make_tune_step",
    "tune",
]


class Cases(NamedTuple):
    """The training cases: starts x0s (B, 4) and their disturbances d (every leaf with a
    leading axis B, one record per start)."""

    x0s: jax.Array
    d: Disturbance


class RobustLossConfig(NamedTuple):
    """Settings of :func:`robust_loss` (hashable: closed over by the jitted step).

    walk: the sampled walk's static config; ``walk.max_steps`` is k, the steps in the loss.
    u_max: torque limit of the command [Nm]; step_min: the guard's step_min [m].
    on_cycle: c, the on-cycle tolerance as a fraction of ‖x*‖ (ρ = 1 on its boundary).
    fail_penalty: p, the cost of a step not survived (and the cap of p tanh(ρ/p)).
    w_tau: weight of the smooth peak torque; temp: its temperature [Nm]; tau_scale [Nm].
    """

    walk: sampled.SampledConfig = sampled.SampledConfig(max_steps=6)
    u_max: float = 10.0
    step_min: float = 0.0
    on_cycle: float = 0.05
    fail_penalty: float = 4.0
    w_tau: float = 0.1
    temp: float = 0.5
    tau_scale: float = 10.0


class RobustAux(NamedTuple):
    """Diagnostics of one loss evaluation (scalars): fail (the soft fraction of steps lost, the
    first term), peak_smooth [Nm], survived (mean steps survived, of k), walked (share of cases
    that complete the k steps), on_cycle (share that walked and end within c ‖x*‖)."""

    fail: jax.Array
    peak_smooth: jax.Array
    survived: jax.Array
    walked: jax.Array
    on_cycle: jax.Array


def robust_loss(K, g: Gait, cases: Cases, cfg: RobustLossConfig):
    """The smooth scorecard surrogate (module docstring; docs/robustness.md §4).

    Args:
      K: gain (4,); g: the gait (its walker is the controller's model, each case's plant is in
        its disturbance); cases: :class:`Cases`; cfg: :class:`RobustLossConfig`.
    Returns:
      (L, :class:`RobustAux`).
    """
    r = sampled.walk_sampled_batch(g, K, cases.x0s, cases.d, cfg.u_max, cfg.step_min, cfg.walk)
    x_star = g.x0
    tol2 = (cfg.on_cycle**2) * jnp.sum(x_star**2)
    rho = jnp.sum((r.x_plus[:, 1:] - x_star[None, None]) ** 2, axis=-1) / tol2  # (B, k)
    p = cfg.fail_penalty
    phi = jnp.where(r.completed, p * jnp.tanh(rho / p), p)
    fail = jnp.mean(phi) / p
    on = r.completed
    peak = cfg.temp * jax.scipy.special.logsumexp(
        jnp.where(on, r.peak_tau, 0.0) / cfg.temp, b=on.astype(jnp.float64)
    )
    peak = jnp.where(jnp.any(on), peak, 0.0)
    value = fail + cfg.w_tau * peak / cfg.tau_scale
    walked = r.completed[:, -1]
    aux = RobustAux(
        fail=fail,
        peak_smooth=peak,
        survived=jnp.mean(r.steps_survived.astype(jnp.float64)),
        walked=jnp.mean(walked.astype(jnp.float64)),
        on_cycle=jnp.mean((walked & (rho[:, -1] <= 1.0)).astype(jnp.float64)),
    )
    return value, aux


class TuneConfig(NamedTuple):
    """Settings of :func:`tune`: projected-Adam iterations, learning rate (in θ, the relative
    gain change), global-norm clip of the gradient."""

    steps: int = 8
    lr: float = 0.02
    clip: float = 1.0


class TuneStep(NamedTuple):
    """One iteration of :func:`tune`: the loss and its diagnostics at iterate ``it`` (0: the
    start), its gain K and Q (P = Q⁻¹ certifies K), its certificate margin [1/s], ‖∂L/∂θ‖
    (grad_norm), whether the projected target of this iteration was accepted (False: refused, the
    iterate stays), whether the SDP ran, and the times of the loss-and-gradient step and of the
    projection [s]."""

    it: int
    loss: float
    fail: float
    peak_smooth: float
    survived: float
    walked: float
    on_cycle: float
    K: tuple
    Q: np.ndarray
    margin: float
    grad_norm: float
    accepted: bool
    sdp: bool
    step_s: float
    project_s: float


@dataclasses.dataclass(frozen=True)
class TuneResult:
    """Result of :func:`tune`: K0 and K (the best certified iterate on the training loss), its
    Q, certificate and the start's, the history (list of :class:`TuneStep`), best_it, and the
    first step's time (includes compilation) [s]."""

    K0: np.ndarray
    K: np.ndarray
    Q: np.ndarray
    certificate: object
    start_certificate: object
    history: list
    best_it: int
    compile_s: float


def loss_and_grad(cfg: RobustLossConfig) -> Callable:
    """(K, g, cases) → ((L, aux), ∂L/∂K) of :func:`robust_loss` by forward mode (``jax.jacfwd``
    over the 4 gain entries: reverse mode cannot pass the walk's ``while_loop``)."""
    V.instance("cfg", cfg, RobustLossConfig)
    return gradient.value_and_grad(
        lambda K, g, cases: robust_loss(K, g, cases, cfg), "forward", has_aux=True
    )


@functools.lru_cache(maxsize=8)
def adam(lr: float, clip: float) -> optax.GradientTransformation:
    """``optax.chain(clip_by_global_norm(clip), adam(lr))``, one object per (lr, clip) (so that
    :func:`make_tune_step` compiles once for every start tuned with the same settings)."""
    return optax.chain(optax.clip_by_global_norm(clip), optax.adam(lr))


@functools.lru_cache(maxsize=8)
def make_tune_step(optimizer: optax.GradientTransformation, cfg: RobustLossConfig):
    """A jitted pure step (θ, opt_state, K0, g, cases) → (θ', opt_state', L, aux, ∂L/∂θ),
    K = K0 ⊙ (1 + θ), the gradient by forward mode (4 tangents through the while_loop); compiled
    once per (optimizer, cfg) and batch shape."""
    lg = loss_and_grad(cfg)

    def vg(th, K0, g, cases):
        (value, aux), grad_K = lg(K0 * (1.0 + th), g, cases)
        return (value, aux), grad_K * K0  # ∂L/∂θ = ∂L/∂K ⊙ K0

    @jax.jit
    def step(th, opt_state, K0, g, cases):
        (value, aux), grad = vg(th, K0, g, cases)
        updates, opt_state = optimizer.update(grad, opt_state, th)
        return optax.apply_updates(th, updates), opt_state, value, aux, grad

    return step


def tune(
    g: Gait,
    Q0,
    Y0,
    cases: Cases,
    cset,
    loss_cfg: RobustLossConfig = RobustLossConfig(),
    cfg: TuneConfig = TuneConfig(),
    log: Callable[[str], None] | None = None,
) -> TuneResult:
    """Projected Adam on :func:`robust_loss` from the certified start K0 = Y0 Q0⁻¹.

    Each iteration: loss and forward-mode gradient at the current (certified) iterate, an Adam
    step in θ, ``cset.project`` of the target, ``cset.certify`` (independent, numpy) of the
    answer; a failed SDP or an uncertified answer is refused (the iterate stays; the optimiser
    state advances, so the next step does not repeat the refused target). Returns the certified
    iterate with the lowest training loss.

    Args:
      g: the gait; Q0, Y0: the start's LMI solution; cases: :class:`Cases` (training draws);
      cset: the projector built from the same start (``lmi.Projector`` or
        ``activeset.ActiveSetProjector``); loss_cfg, cfg: settings; log: printer (None: silent).
    Raises:
      InputError: if the start is not certified by ``cset``.
    """
    V.instance("loss_cfg", loss_cfg, RobustLossConfig)
    V.instance("cfg", cfg, TuneConfig)
    V.count("cfg.steps", cfg.steps, lo=0)
    V.number("cfg.lr", cfg.lr, positive=True)
    V.number("cfg.clip", cfg.clip, positive=True)
    V.instance("cases", cases, Cases)
    if not (hasattr(cset, "certify") and hasattr(cset, "project")):
        raise InputError(f"cset must be a projector (project, certify), got {V.show(cset)}")
    V.batch("cases.x0s", cases.x0s)
    Q = np.asarray(V.matrix("Q0", Q0, 4, symmetric_pd=True))
    K0 = np.linalg.solve(Q, np.asarray(V.vector("Y0", Y0, 4)))
    cert0 = cset.certify(K0, Q)
    if not cert0.certified:
        raise InputError(f"the start gain is not certified (margin {cert0.margin:.3g})")
    opt = adam(float(cfg.lr), float(cfg.clip))
    step = make_tune_step(opt, loss_cfg)
    K0j = jnp.asarray(K0)
    th, opt_state = jnp.zeros(4), opt.init(jnp.zeros(4))
    K, cert = K0, cert0
    history, best, compile_s = [], (np.inf, K, Q, cert, 0), 0.0
    for it in range(cfg.steps + 1):
        t0 = time.perf_counter()
        th_new, opt_state_new, value, aux, grad = step(th, opt_state, K0j, g, cases)
        value = float(value)
        step_s = time.perf_counter() - t0
        compile_s = step_s if it == 0 else compile_s
        if value < best[0]:
            best = (value, K, Q, cert, it)
        rec_K, rec_Q, rec_margin = K, Q, cert.margin
        t1 = time.perf_counter()
        accepted, sdp = True, False
        if it < cfg.steps:  # the last evaluation only records the final iterate
            try:
                proj = cset.project(K0 * (1.0 + np.asarray(th_new)), Q)
            except LMIError:  # a failed SDP is refused like an uncertified answer
                proj = None
            accepted, sdp = proj is not None, proj is None or proj.sdp
            if accepted:
                c = cset.certify(proj.K, proj.Q)
                accepted = bool(c.certified) and bool(np.all(np.isfinite(proj.K)))
            if accepted:
                K, Q, cert = np.asarray(proj.K), np.asarray(proj.Q), c
                th = jnp.asarray(K / K0 - 1.0)
            opt_state = opt_state_new
        rec = TuneStep(
            it=it,
            loss=value,
            fail=float(aux.fail),
            peak_smooth=float(aux.peak_smooth),
            survived=float(aux.survived),
            walked=float(aux.walked),
            on_cycle=float(aux.on_cycle),
            K=tuple(map(float, rec_K)),
            Q=rec_Q,
            margin=float(rec_margin),
            grad_norm=float(np.linalg.norm(np.asarray(grad))),
            accepted=accepted,
            sdp=sdp,
            step_s=step_s,
            project_s=time.perf_counter() - t1,
        )
        history.append(rec)
        if log is not None:
            log(
                f"it {it:3d}  loss {value:.4f}  fail {rec.fail:.4f}  peak {rec.peak_smooth:5.2f}"
                f" Nm  walked {rec.walked:.3f}  on cycle {rec.on_cycle:.3f}"
                f"  |g| {rec.grad_norm:.2e}  step {step_s:.1f}s{'' if accepted else '  REFUSED'}"
            )
    _, Kb, Qb, certb, best_it = best
    return TuneResult(
        K0=K0,
        K=np.asarray(Kb),
        Q=Qb,
        certificate=certb,
        start_certificate=cert0,
        history=history,
        best_it=best_it,
        compile_s=compile_s,
    )

"""Gradient-based refinement of a certified gain that keeps every iterate certified.

docs/method.md §9. The LMI gains of :mod:`jaxacro.lmi` (paper (51), §4.3) are a *certified*
start. Their peak hip torque on the paper's test case (20% velocity errors, docs/method.md §10) is
then reduced by projected gradient descent through the vmapped closed-loop rollout of
:mod:`jaxacro.rollout`.

* **Loss** (:func:`loss`): a smooth maximum over time and over the training batch of |τ2|
  (log-sum-exp with a temperature in Nm: max ≤ smax ≤ max + temp·log n) divided by a torque
  scale, plus a tracking term, the batch mean of (‖x(T) − x_ref(T)‖ / ‖x(0) − x_ref(0)‖)², plus a
  barrier on |s(q)| (paper (24)) for trajectories that head for the singular set. The gradient of
  a hard max would go to one sample and one time; the smooth one spreads over the near-peaks.
* **Variables and step** (:func:`make_step`): the relative gain change θ, K = K₀ ⊙ (1 + θ)
  (the gains span 24 … 3·10³, so a unit step in θ means the same for every entry);
  ``optax.chain(clip_by_global_norm, adam)``; one jitted pure function compiled once.
* **Map back** (:class:`jaxacro.projection.Projector`): after every step the target gain K_t is
  replaced by the nearest gain (in a fixed metric in gain space) that the vertex LMIs certify with
  decay rate γ; a target the current Q already certifies is kept without solving.

Every accepted iterate's K is checked by the independent certificate
:func:`jaxacro.lmi.certify` (numpy, no solver) on the polytope's vertices and on the μ(t)
samples; a projected gain that the certificate rejects, or a projection whose SDP fails, is not
accepted (the previous, certified iterate is kept and the step counted as rejected). So every
iterate of :func:`refine` is certified.

Under the torque limit (docs/saturation.md §6 and §9), a
:class:`SectorRegion` adds to the projection the conditions that the δ-box of radius R lies in a
sector-certified ellipsoid E = {eᵀQ⁻¹e ≤ 1} (:func:`jaxacro.satcert.region_constraints`), and an
iterate is accepted only if :func:`jaxacro.satcert.check` (numpy) also re-checks that
certificate for the box of radius R.

What is minimised is an :class:`Objective` (the loss, its model and reference, its settings,
its differentiation and its training data): :meth:`Objective.one_step` here; the walking
objectives (the first k steps of the walk, docs/walking.md §10, and the robustness scorecard,
docs/robustness.md §4) are built by :mod:`jaxacro.walking.tuning` and run through the same loop
and projection. The defaults of
:class:`LossConfig` and :class:`RefineConfig` are the settings of the published comparison
(README, "Certified vs tuned"); the study's own presets (starts, batch sizes, seeds) are those of
``experiments/common/refine.py``. :func:`refine` prints nothing unless given ``log``.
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

from . import gradient, lmi, montecarlo, projection, rollout, satcert
from . import validate as V
from .errors import InputError, LMIError
from .model import Params, theta
from .reference import Reference, reference_state

__all__ = [
    "LossConfig",
    "LossAux",
    "RefineConfig",
    "StepInfo",
    "RefineResult",
    "smooth_max",
    "alive_mask",
    "loss",
    "make_optimizer",
    "make_step",
    "Objective",
    "starts",
    "refine",
    "progress_line",
    "SectorRegion",
    "sample_deltas",
]


# ----------------------------------------------------------------------------------------------
# Loss


class LossConfig(NamedTuple):
    """Weights of the refinement loss (hashable: closed over by the jitted step).

    temp: temperature of the smooth maximum [Nm] (smaller: closer to the hard max).
    tau_scale: torque scale [Nm] dividing the smooth peak (makes the peak term O(1)).
    w_track: weight of the tracking term mean_b (‖x_b(T) − x_ref(T)‖ / ‖x_b(0) − x_ref(0)‖)².
    w_sing: weight of the barrier that keeps |s(q)| (paper (24)) away from 0.
    s_warn, s_width: the barrier is softplus((s_warn − min_t |s(q(t))|) / s_width) [1].
    fail_penalty: the (constant) tracking term of a failed trajectory.
    tau_cap: |τ| enters the smooth max as tau_cap·tanh(|τ|/tau_cap) [Nm]: the spikes near
      s(q) = 0 (α → 0) of a failing trajectory reach 10⁴ Nm and would otherwise dominate.
    eps: smoothing of |τ| = sqrt(τ² + eps²) [Nm].
    n_steps: RK4 steps of the training rollout.
    """

    temp: float = 0.5
    tau_scale: float = 10.0
    w_track: float = 0.1
    w_sing: float = 1.0
    s_warn: float = 1.0
    s_width: float = 0.2
    fail_penalty: float = 4.0
    tau_cap: float = 100.0
    eps: float = 1e-3
    n_steps: int = rollout.DEFAULT.n_steps


class LossAux(NamedTuple):
    """Diagnostics of one loss evaluation (scalars).

    peak_smooth: the smooth maximum of |τ2| [Nm]; peak_max: max over the batch of the per-case
    peak |τ2| [Nm]; peak_mean: batch mean of the per-case peak [Nm] (peaks up to a failure);
    track: mean relative final error squared (failed cases: fail_penalty); failed: fraction of
    the batch with a failure flag; min_s: smallest |s(q)| met.
    """

    peak_smooth: jax.Array
    peak_max: jax.Array
    peak_mean: jax.Array
    track: jax.Array
    failed: jax.Array
    min_s: jax.Array


def smooth_max(x, temp, where=None):
    """temp · log Σ exp(x / temp) over all entries (optionally only where ``where``):
    max x ≤ smooth_max ≤ max x + temp·log n."""
    temp = V.number("temp", temp, positive=True)
    return temp * jax.scipy.special.logsumexp(x / temp, b=None if where is None else where)


def alive_mask(x):
    """Nodes before a failure, (..., N+1) floats: the rollout freezes a failed trajectory at its
    last good state (``rollout`` docstring), so a node is alive until two consecutive states are
    exactly equal (impossible on a moving trajectory)."""
    frozen = jnp.all(x[..., 1:, :] == x[..., :-1, :], axis=-1)
    ok = jnp.cumprod(1.0 - frozen.astype(jnp.float64), axis=-1)
    return jnp.concatenate([jnp.ones_like(ok[..., :1]), ok], axis=-1)


def _abs_s(plant: Params, x):
    """|s(q)| = |det Φ2 / d11| (paper (24)) at states x (..., 4)."""
    th = theta(plant)
    q1, q2 = x[..., 0], x[..., 1]
    d11 = th.theta1 + th.theta2 + 2 * th.theta3 * jnp.cos(q2)
    d12 = th.theta2 + th.theta3 * jnp.cos(q2)
    r1 = th.g * (th.theta4 * jnp.cos(q1) + th.theta5 * jnp.cos(q1 + q2))
    r2 = th.g * th.theta5 * jnp.cos(q1 + q2)
    return jnp.abs((d11 * r2 - d12 * r1) / d11)


def loss(K, plant: Params, ref: Reference, x0s, cfg: LossConfig):
    """Smooth peak torque plus tracking term over a batch of initial states (docs/method.md §9).

        L = smax_{b,t}(c·tanh(|τ_b(t)|/c); temp) / tau_scale + w_track · mean_b ρ_b
            + w_sing · mean_b softplus((s_warn − min_t |s(q_b(t))|) / s_width),

    ρ_b = (‖x_b(T) − x_ref(T)‖ / ‖x_b(0) − x_ref(0)‖)² (a smooth version of the project's
    success criterion ``rollout.tracks``, docs/method.md §7) for a trajectory that stays regular
    and the constant fail_penalty for one that fails. The smooth max and the minimum of |s| run
    over the nodes before a failure only: after it the rollout's torques are those of a frozen
    state and carry no meaning; the barrier gives a failing trajectory a gradient that points away
    from the singular set s(q) = 0 where it failed.

    Args:
      K: gain, shape (4,) (u = K e).
      plant: model; ref: reference step.
      x0s: initial states, shape (B, 4).
      cfg: ``LossConfig``.
    Returns:
      (L, ``LossAux``).
    """
    V.instance("cfg", cfg, LossConfig)
    tr = rollout.rollout_batch(plant, ref, K, x0s, cfg=rollout.RolloutConfig(n_steps=cfg.n_steps))
    alive = jax.lax.stop_gradient(alive_mask(tr.x))  # (B, N+1)
    a = jnp.sqrt(tr.tau**2 + cfg.eps**2)
    a = cfg.tau_cap * jnp.tanh(a / cfg.tau_cap)
    peak_s = smooth_max(a, cfg.temp, where=alive)
    failed = tr.flags.failed
    x_ref_T = reference_state(ref, ref.T)
    e0 = jnp.sum((tr.x[:, 0] - ref.x[0][None]) ** 2, axis=-1)
    eT = jnp.sum((tr.x[:, -1] - x_ref_T[None]) ** 2, axis=-1)
    # a case with zero initial error has e0 = 0: floor the squared norm at 1e-12
    rho = jnp.where(failed, cfg.fail_penalty, eT / jnp.maximum(e0, 1e-12))
    track = jnp.mean(rho)
    s_alive = jnp.where(alive > 0, _abs_s(plant, tr.x), jnp.inf)
    min_s = jnp.min(s_alive, axis=1)
    barrier = jnp.mean(jax.nn.softplus((cfg.s_warn - min_s) / cfg.s_width))
    value = peak_s / cfg.tau_scale + cfg.w_track * track + cfg.w_sing * barrier
    peaks = jnp.max(jnp.abs(tr.tau) * alive, axis=1)
    aux = LossAux(
        peak_smooth=peak_s,
        peak_max=jnp.max(peaks),
        peak_mean=jnp.mean(peaks),
        track=track,
        failed=jnp.mean(failed.astype(jnp.float64)),
        min_s=jnp.min(min_s),
    )
    return value, aux


# ----------------------------------------------------------------------------------------------
# Optimiser step


@functools.lru_cache(maxsize=8)
def make_optimizer(lr: float = 0.02, clip: float = 1.0) -> optax.GradientTransformation:
    """``optax.chain(optax.clip_by_global_norm(clip), optax.adam(lr))`` (brax/optax idiom), one
    object per (lr, clip), so that :func:`make_step` compiles once for every start refined with
    the same settings."""
    lr, clip = V.number("lr", lr, positive=True), V.number("clip", clip, positive=True)
    return optax.chain(optax.clip_by_global_norm(clip), optax.adam(lr))


@functools.lru_cache(maxsize=8)
def make_step(
    optimizer: optax.GradientTransformation, cfg, loss_fn=loss, forward_mode: bool = False
):
    """A jitted pure step (θ, opt_state, K0, plant, ref, x0s) → (θ', opt_state', L, aux, |g|).

    K = K0 ⊙ (1 + θ); θ' is the unprojected iterate (the caller projects K0 ⊙ (1 + θ')). The
    optimiser and the loss configuration are closed over, everything else is a traced argument,
    so the function compiles once per batch shape (``step._cache_size() == 1`` after two calls);
    the same arguments (the same optimizer object) return the same compiled step.
    ``loss_fn(K, plant, ref, x0s, cfg) -> (L, aux)``: :func:`loss` (reverse mode, the faster
    one on XLA:CPU: docs/performance.md §4) or ``walking.tuning.walk_loss`` with ``forward_mode``
    (:func:`jaxacro.gradient.value_and_grad`, 4 tangents): a failure masked by ``jnp.where``
    inside the hybrid rollout sends 0·∞ = NaN into a reverse-mode gradient, while a
    forward-mode tangent of the masked branch is discarded with it (docs/walking.md §10).
    """

    def f(th, K0, plant, ref, x0s):
        return loss_fn(K0 * (1.0 + th), plant, ref, x0s, cfg)

    vg = gradient.value_and_grad(f, "forward" if forward_mode else "reverse", has_aux=True)

    @jax.jit
    def step(th, opt_state, K0, plant, ref, x0s):
        (value, aux), g = vg(th, K0, plant, ref, x0s)
        updates, opt_state = optimizer.update(g, opt_state, th)
        th = optax.apply_updates(th, updates)
        return th, opt_state, value, aux, optax.tree.norm(g)

    return step


# ----------------------------------------------------------------------------------------------
# The loop


class RefineConfig(NamedTuple):
    """Settings of :func:`refine`: iterations (projected-Adam steps), Adam learning rate (in θ,
    relative gain change), global-norm clip of the gradient, and how often to print progress
    (0: never)."""

    steps: int = 60
    lr: float = 0.03
    clip: float = 1.0
    print_every: int = 5


class StepInfo(NamedTuple):
    """One iteration of :func:`refine`.

    loss and aux (the objective's diagnostics as floats: a :class:`LossAux` for the one-step
    and walking objectives, ``walking.tuning.RobustAux`` for the robustness one; read them as
    ``info.peak_max``, the same as ``info.aux.peak_max``) are evaluated at iterate ``it``
    (iterate 0 is the start); margin is the certificate margin of iterate ``it`` [1/s]; K its
    gain, Q (4, 4) its Q (P = Q⁻¹ certifies K); grad_norm: ‖∂L/∂θ‖; step_s (loss, gradient and
    Adam update) and project_s (map back and certificate) [s]; sdp: whether the SDP ran; sdp_s:
    its solve time [s]; accepted: False if the certificate rejected the mapped point; region:
    the numpy :func:`jaxacro.satcert.check` of iterate ``it``'s sector certificate and sector:
    its multiplier (G (4,), T) with P = Q⁻¹ (both None without a :class:`SectorRegion`).
    """

    it: int
    loss: float
    aux: NamedTuple
    margin: float
    K: tuple
    Q: np.ndarray
    grad_norm: float
    step_s: float
    project_s: float
    sdp: bool
    sdp_s: float
    accepted: bool
    region: satcert.Check | None = None
    sector: tuple | None = None

    def __getattr__(self, name: str):
        """A diagnostic of the loss by name (``info.peak_max`` is ``info.aux.peak_max``)."""
        if name.startswith("_"):
            raise AttributeError(name)
        try:
            return getattr(self.aux, name)
        except AttributeError:
            raise AttributeError(f"StepInfo has no field or diagnostic {name!r}") from None


@dataclasses.dataclass(frozen=True)
class SectorRegion:
    """The saturation certificate every iterate of :func:`refine` keeps (docs/saturation.md §9).

    The δ-box |δ|∞ ≤ ``region`` lies in E = {eᵀQ⁻¹e ≤ 1}, Q the iterate's own Lyapunov matrix,
    and V = eᵀQ⁻¹e decays at ``rate`` on E under the torque limit by the generalised sector
    condition (multiplier G, T), at every vertex (and μ sample).

    Attributes:
      vertices: (m, 3) μ-vertices; J: (4, 2) e(0) = J δ; sat: the saturation model (±u_max);
      region: R > 0; rate: ρ [1/s]; samples: optional (n, 3) μ samples for the check;
      G0, T0: the start's sector multiplier (its certificate with P = Q0⁻¹).
    """

    vertices: np.ndarray
    J: np.ndarray
    sat: satcert.SaturationModel
    region: float
    rate: float
    G0: np.ndarray
    T0: float
    samples: np.ndarray | None = None

    def __post_init__(self):
        set_ = functools.partial(object.__setattr__, self)
        set_("vertices", np.asarray(V.batch("vertices", self.vertices, 3)))
        set_("J", np.asarray(V.array("J", self.J, (4, 2))))
        V.instance("sat", self.sat, satcert.SaturationModel, "a satcert.SaturationModel")
        set_("region", V.number("region", self.region, positive=True))
        set_("rate", V.number("rate", self.rate, nonneg=True))
        set_("G0", np.asarray(V.vector("G0", self.G0, 4)))
        set_("T0", V.number("T0", self.T0))
        if self.samples is not None:
            set_("samples", np.asarray(V.batch("samples", self.samples, 3)))

    @classmethod
    def of(cls, cert: satcert.EllipsoidCertificate, vertices, J, sat, region, samples=None):
        """From a start's sector certificate (Q0 = cert.P⁻¹; its radius should be ≥ region)."""
        V.instance("cert", cert, satcert.EllipsoidCertificate)
        cert.require()
        return cls(
            vertices=np.asarray(vertices),
            J=np.asarray(J),
            sat=sat,
            region=float(region),
            rate=cert.rate,
            G0=cert.G,
            T0=cert.T,
            samples=samples,
        )

    def constraints(self) -> projection.ExtraConstraints:
        """The ``extra`` hook of :class:`jaxacro.projection.Projector`."""
        return satcert.region_constraints(self.vertices, self.J, self.sat, self.region, self.rate)

    def multiplier(self, proj: projection.Projection, basis: lmi.Basis):
        """(G (4,), T) of a projection: G = ū ŵ Q̃⁻¹ T⁻¹, T = 1/(ū d4 ŝ) from the hook's own
        variables (W = G Q = ū ŵ diag(d), S = T⁻¹ = ū d4 ŝ; docs/saturation.md §5)."""
        ub, d = self.sat.w_limit, np.asarray(basis.d)
        if not proj.extra or "sat_wh" not in proj.extra or "sat_sh" not in proj.extra:
            raise InputError("the projection carries no sector multiplier (no region constraints)")
        Qt, _ = basis.to_scaled(proj.Q, np.zeros(4))
        G = ub * np.linalg.solve(Qt, proj.extra["sat_wh"].reshape(4)) / d
        sh = float(proj.extra["sat_sh"])
        return G, (1.0 / (ub * d[3] * sh) if sh > 0 else float("nan"))

    def check(self, K, Q, G, T) -> satcert.Check:
        """:func:`jaxacro.satcert.check` (numpy) of the sector certificate P = Q⁻¹, G, T for
        the box of radius ``region``."""
        P = np.linalg.inv(np.asarray(Q, dtype=np.float64))
        return satcert.check(
            K,
            0.5 * (P + P.T),
            self.vertices,
            self.J,
            self.sat,
            self.rate,
            self.region,
            G,
            T,
            self.samples,
        )


@dataclasses.dataclass(frozen=True)
class RefineResult:
    """Result of :func:`refine`.

    K0, K: start and best gains (4,); Q: the best iterate's Q (P = Q⁻¹ certifies K);
    certificate, start_certificate: ``lmi.Certificate`` of K and K0; history: list of
    ``StepInfo``; best_it: the iterate with the lowest training loss; compile_s: first-step time
    (includes compilation) [s]; projector_build_s: time to build the SDP [s].
    """

    K0: np.ndarray
    K: np.ndarray
    Q: np.ndarray
    certificate: lmi.Certificate
    start_certificate: lmi.Certificate
    history: list
    best_it: int
    compile_s: float
    projector_build_s: float


def starts(x0s) -> jax.Array:
    """The training data of the one-step and walking objectives: initial states x0s (B, 4),
    validated."""
    return jnp.asarray(V.batch("x0s", x0s))


class Objective(NamedTuple):
    """What :func:`refine` minimises: ``loss_fn(K, plant, ref, data, cfg) -> (L, aux)``.

    Fields: plant (the simulated model), ref (its reference: a ``reference.Reference``, a
    ``Gait``), cfg (the loss's settings, hashable: closed over by the jitted step), loss_fn,
    forward_mode (differentiate in forward mode, :func:`make_step`), data (validates and
    converts refine's training data: :func:`starts`, initial states (B, 4), unless the loss
    takes other cases). Build it with :meth:`one_step` (docs/method.md §9),
    ``walking.tuning.walking_objective`` (docs/walking.md §10) or
    ``walking.tuning.robust_objective`` (the robustness scorecard, docs/robustness.md §4).
    """

    plant: object
    ref: object
    cfg: object
    loss_fn: Callable = loss
    forward_mode: bool = False
    data: Callable = starts

    @classmethod
    def one_step(cls, plant: Params, ref: Reference, cfg: LossConfig = LossConfig()) -> Objective:
        """:func:`loss` on the reference step ``ref`` of ``plant`` (reverse mode)."""
        V.instance("cfg", cfg, LossConfig)
        return cls(plant=plant, ref=ref, cfg=cfg, loss_fn=loss, forward_mode=False)


_NOT_MAPPED = {"project_s": 0.0, "sdp": False, "sdp_s": 0.0, "accepted": True}
"""The map-back fields of a :class:`StepInfo` whose target is not mapped (the last iterate)."""


def _start(start) -> tuple[np.ndarray, np.ndarray]:
    """(Q0, Y0) of a start: an object with ``Q`` and ``Y`` (an ``lmi.LMIResult``) or a pair."""
    if hasattr(start, "Q") and hasattr(start, "Y"):
        Q0, Y0 = start.Q, start.Y
    elif isinstance(start, tuple | list) and len(start) == 2:
        Q0, Y0 = start
    else:
        raise InputError(
            f"start must be an lmi.LMIResult (Q, Y) or a pair (Q0, Y0), got {V.show(start)}"
        )
    Q = np.asarray(V.matrix("Q0", Q0, 4, symmetric_pd=True))
    return Q, np.asarray(V.vector("Y0", Y0, 4))


def refine(
    start,
    x0s,
    projector: projection.Projector,
    *,
    objective: Objective,
    cfg: RefineConfig = RefineConfig(),
    keep: SectorRegion | None = None,
    optimizer: optax.GradientTransformation | None = None,
    log: Callable[[str], None] | None = None,
) -> RefineResult:
    """Projected Adam from the certified start K0 = Y0 Q0⁻¹; every iterate certified.

    Each iteration: loss and gradient at the current (certified) iterate, an Adam step in θ, the
    map back onto the certified set (``projector``), the independent certificate. Returns the
    certified iterate with the lowest training loss (the start included), so the result is never
    worse on the training batch than the start.

    Args:
      start: the certified start, an ``lmi.LMIResult`` (its Q, Y) or a pair (Q0, Y0).
      x0s: training initial states (B, 4).
      projector: the map back (``projection.Projector`` or ``projection.ActiveSetProjector``,
        built from the same start).
      objective: an :class:`Objective` (:meth:`Objective.one_step`,
        ``walking.tuning.walking_objective``, ``walking.tuning.robust_objective``).
      cfg: :class:`RefineConfig`.
      keep: a saturation certificate every iterate must also carry (``projector`` built with
        ``extra=keep.constraints()`` from Q0 = P⁻¹ of the start's sector certificate); each
        iterate's :func:`satcert.check` is recorded in ``StepInfo.region``.
      optimizer: None: :func:`make_optimizer` (cfg.lr, cfg.clip).
      log: a printer for the progress lines every ``cfg.print_every`` iterations (None: silent).
    Raises:
      InputError: bad arguments, or a start that is not certified or does not satisfy the
        projector's LMIs.
    """
    V.instance("cfg", cfg, RefineConfig)
    V.count("cfg.steps", cfg.steps, lo=0)
    V.number("cfg.lr", cfg.lr, positive=True)
    V.number("cfg.clip", cfg.clip, positive=True)
    V.count("cfg.print_every", cfg.print_every, lo=0)
    V.instance("objective", objective, Objective, "a refine.Objective")
    for field in ("loss_fn", "data"):
        if not callable(getattr(objective, field)):
            value = getattr(objective, field)
            raise InputError(f"objective.{field} must be callable, got {V.show(value)}")
    try:
        hash(objective.cfg)
    except TypeError:
        raise InputError(
            f"objective.cfg must be hashable (the jitted step closes over it), got "
            f"{V.show(objective.cfg)}"
        ) from None
    if not (hasattr(projector, "certify") and hasattr(projector, "project")):
        V.instance("projector", projector, projection.Projector, "a projection.Projector")
    if keep is not None:
        V.instance("keep", keep, SectorRegion)
    if log is not None and not callable(log):
        raise InputError(f"log must be callable or None, got {V.show(log)}")
    data = objective.data(x0s)
    Q, Y0 = _start(start)
    K0 = np.linalg.solve(Q, Y0)
    cset = projector
    plant, ref = objective.plant, objective.ref
    cert0 = cset.certify(K0, Q)
    if not cert0.certified or cset.lmi_slack(K0, Q) < 0:
        raise InputError(
            f"the start gain is not certified with margin {cset.margin} "
            f"(certificate margin {cert0.margin:.3g})"
        )
    reg, mult = None, None
    if keep is not None:
        if not cset.has_extra:
            raise InputError("keep needs a projector built with extra=keep.constraints()")
        mult = (np.asarray(keep.G0), float(keep.T0))
        reg = keep.check(K0, Q, *mult)
        if not reg.certified:
            raise InputError(
                f"the start gain carries no sector certificate for the box of radius "
                f"{keep.region:g} with P = Q0⁻¹ (corners {reg.corners:.6f}, inclusion "
                f"{reg.inclusion:.6f}, rate {reg.rate_vertices:.3g})"
            )
    opt = make_optimizer(cfg.lr, cfg.clip) if optimizer is None else optimizer
    step = make_step(opt, objective.cfg, objective.loss_fn, objective.forward_mode)
    K0j = jnp.asarray(K0)
    th = jnp.zeros(4)
    opt_state = opt.init(th)
    K, cert = K0, cert0
    history, certs = [], []
    for it in range(cfg.steps + 1):
        t0 = time.perf_counter()
        th_new, opt_state_new, value, aux, gn = step(th, opt_state, K0j, plant, ref, data)
        value = float(value)  # waits for the step (dispatch is asynchronous)
        step_s = time.perf_counter() - t0
        rec = StepInfo(
            it=it,
            loss=value,
            aux=jax.tree.map(float, aux),
            margin=float(cert.margin),
            K=tuple(map(float, K)),
            Q=Q,
            grad_norm=float(gn),
            step_s=step_s,
            region=reg,
            sector=mult,
            **_NOT_MAPPED,
        )
        certs.append(cert)
        if it < cfg.steps:  # the last evaluation only records the final iterate
            t1 = time.perf_counter()
            K_t = K0 * (1.0 + np.asarray(th_new))
            try:
                proj = cset.project(K_t, Q)
            except LMIError:  # the SDP failed: the step is rejected like an uncertified one
                proj = None
            if proj is None:
                sdp, sdp_s, accepted = True, time.perf_counter() - t1, False
            else:
                sdp, sdp_s = proj.sdp, proj.solve_s
                c = cset.certify(proj.K, proj.Q)
                accepted = bool(c.certified) and bool(np.all(np.isfinite(proj.K)))
            if keep is not None and accepted:
                new_mult = keep.multiplier(proj, cset.basis)
                new_reg = keep.check(proj.K, proj.Q, *new_mult)
                accepted = bool(new_reg.certified)
            if accepted:
                K, Q, cert = proj.K, proj.Q, c
                if keep is not None:
                    reg, mult = new_reg, new_mult
                th = jnp.asarray(proj.K / K0 - 1.0)
            # the optimiser state advances even on a rejection (the iterate stays the last
            # certified one): otherwise the next, pure step would repeat the rejected target
            opt_state = opt_state_new
            rec = rec._replace(
                project_s=time.perf_counter() - t1, sdp=sdp, sdp_s=sdp_s, accepted=accepted
            )
        history.append(rec)
        if log is not None and cfg.print_every and (it % cfg.print_every == 0 or it == cfg.steps):
            log(progress_line(rec))
    losses = np.array([h.loss for h in history])
    best_it = int(np.argmin(np.where(np.isnan(losses), np.inf, losses)))
    return RefineResult(
        K0=K0,
        K=np.asarray(history[best_it].K),
        Q=history[best_it].Q,
        certificate=certs[best_it],
        start_certificate=cert0,
        history=history,
        best_it=best_it,
        compile_s=history[0].step_s,
        projector_build_s=cset.build_s,
    )


def progress_line(info: StepInfo) -> str:
    """One line of :func:`refine`'s progress: the iterate, its loss and diagnostics, margin,
    gradient norm, and the times of the step and of the map back."""
    parts = "  ".join(f"{k} {v:.4g}" for k, v in info.aux._asdict().items())
    return (
        f"it {info.it:4d}  loss {info.loss:8.4f}  {parts}  margin {info.margin:.2e}"
        f"  |g| {info.grad_norm:7.1e}  step {info.step_s:4.2f}s  map {info.project_s:4.2f}s"
        f"{' (SDP)' if info.sdp else ''}{'' if info.accepted else '  REJECTED'}"
    )


# ----------------------------------------------------------------------------------------------
# Initial errors


def sample_deltas(n: int, seed: int, bound: float = 0.2) -> np.ndarray:
    """n relative velocity errors δ ~ U[−bound, bound]², seeded; dq(0) = dq_ref(0)·(1 + δ)
    (bound: the paper's 20%, ``montecarlo.draw``'s default).

    The sampling of the Monte-Carlo sweeps (``montecarlo.draw(n, seed).delta_dq``), so a
    held-out batch of seed s is the first n cases of the sweep of seed s.
    """
    bound = V.number("bound", bound, nonneg=True)
    return montecarlo.draw(n, seed, dq_span=bound).delta_dq

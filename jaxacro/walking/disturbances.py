"""The disturbances of the walking scorecard (SPEC §13): one record per run, replayable from
numbers; docs/robustness.md §1.

A :class:`Disturbance` is a small immutable pytree that holds every number a disturbed walk
needs besides the gait, the gain and the start (``jaxacro.sampled.walk_sampled`` consumes it):
the plant (a ``Walker``: plant-only parameter changes), the control rate f_c, the torque
response k_resp, the delay in samples, the velocity- and torque-noise levels, the measurement
filter's coefficient, the push (step, time, impulse), the footfall heights and the noise key.
Batches carry a leading axis on the leaves that differ per trajectory (``jax.vmap``).

Random parts are drawn from keys split per trajectory (common random numbers): the push instant
and the footfall heights from ``fold_in(key(seed), trajectory)``, the noise from
``fold_in(fold_in(fold_in(fold_in(key(seed), trajectory), 3), step), sample)`` inside the
walk, so that the same seed gives the same draws for every design and every level (only the
scale changes); ``sample_noise(step_key(key, step), sample)`` gives one sample's normals.

Conventions where SPEC §13 is silent (stated in docs/robustness.md and in the study's JSON):
  * the measurement filter is first-order, y_k = y_{k−1} + a (ỹ_k − y_{k−1}),
    a = 1 − exp(−2π f_cut / f_c), f_cut = ``FILTER_CUTOFF_HZ`` = 100 Hz, started at each step's
    first (contact-triggered) measurement (the controller knows that the legs were swapped);
  * the response filter starts from τ_ref(0) (before the run the applied torque is τ_ref);
  * the delay is a whole number of samples, round(d f_c);
  * the push instant is uniform in (0.1 T, 0.9 T) of step ``PUSH_STEP`` = 3 (SPEC §13).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import InputError
from .walker import Walker

__all__ = [
    "FILTER_CUTOFF_HZ",
    "PUSH_STEP",
    "PUSH_WINDOW",
    "Disturbance",
    "nominal",
    "filter_coefficient",
    "delay_samples",
    "trajectory_key",
    "draw_push_times",
    "draw_terrain",
    "step_key",
    "sample_noise",
]

FILTER_CUTOFF_HZ = 100.0  # cutoff of the first-order velocity filter [Hz], docs/robustness.md §1
PUSH_STEP = 3  # the push comes in the third step (steps counted from 1), SPEC §13
PUSH_WINDOW = (0.1, 0.9)  # push_time uniform in (0.1 T, 0.9 T), SPEC §13

# sub-keys of a trajectory's key (fold_in data), one per random ingredient
_PUSH, _TERRAIN, _NOISE = 1, 2, 3


class Disturbance(NamedTuple):
    """Every number of one disturbed run besides gait, gain and start (a pytree).

    Fields (scalars unless stated; a leading batch axis under ``vmap``):
      plant: the simulated walker (dynamics, guard geometry, impact); the controller keeps the
        gait's walker (plant-only parameter changes).
      rate_hz: the control rate f_c [Hz] (ignored by the continuous walk, f_c = ∞).
      k_resp: torque response τ_k = τ_{k−1} + k_resp (τ_cmd,k − τ_{k−1}); 1: perfect.
      delay: the applied command is that of ``delay`` samples earlier (int32).
      velocity_sigma: σ of the velocity measurement noise [rad/s] (per sample, both joints).
      velocity_alpha: the measurement filter's coefficient a ∈ (0, 1] (1: raw).
      torque_sigma: σ of the torque noise [Nm] (per sample, added last).
      push_step: the step of the push, counted from 1 (0: no push) (int32).
      push_time: its instant on that step's clock [s].
      push_impulse: the horizontal impulse P on the hip [N s] (> 0 forward).
      terrain: footfall heights [m], terrain[k] the height of footfall k + 1 relative to the
        stance foot of step k + 1, shape (N,).
      key: the trajectory's noise key (uint32 (2,), ``trajectory_key``).
    """

    plant: Walker
    rate_hz: jax.Array
    k_resp: jax.Array
    delay: jax.Array
    velocity_sigma: jax.Array
    velocity_alpha: jax.Array
    torque_sigma: jax.Array
    push_step: jax.Array
    push_time: jax.Array
    push_impulse: jax.Array
    terrain: jax.Array
    key: jax.Array

    def replace(self, **changes) -> Disturbance:
        """A copy with some fields changed (``_replace``)."""
        return self._replace(**changes)


def nominal(walker: Walker, n_steps: int, rate_hz: float = 1000.0, seed: int = 0) -> Disturbance:
    """The undisturbed run at f_c = rate_hz: the nominal plant, k_resp = 1, no delay, no noise,
    no push, level ground; the noise key of trajectory 0 of ``seed``."""
    if not (isinstance(n_steps, int) and n_steps >= 1):
        raise InputError(f"n_steps must be a positive integer, got {n_steps!r}")
    f = jnp.float64
    return Disturbance(
        plant=walker,
        rate_hz=f(rate_hz),
        k_resp=f(1.0),
        delay=jnp.int32(0),
        velocity_sigma=f(0.0),
        velocity_alpha=f(1.0),
        torque_sigma=f(0.0),
        push_step=jnp.int32(0),
        push_time=f(0.0),
        push_impulse=f(0.0),
        terrain=jnp.zeros(n_steps, dtype=f),
        key=trajectory_key(seed, 0),
    )


def filter_coefficient(rate_hz: float, cutoff_hz: float = FILTER_CUTOFF_HZ) -> float:
    """a = 1 − exp(−2π f_cut / f_c): the first-order low-pass y_k = y_{k−1} + a (ỹ_k − y_{k−1})
    that samples the continuous filter ẏ = 2π f_cut (ỹ − y) exactly under a hold."""
    if not (rate_hz > 0 and cutoff_hz > 0) or math.isinf(rate_hz):
        raise InputError(f"the filter needs a finite rate and cutoff, got {rate_hz}, {cutoff_hz}")
    return 1.0 - math.exp(-2 * math.pi * cutoff_hz / rate_hz)


def delay_samples(delay_s: float, rate_hz: float) -> int:
    """round(d f_c): the delay in whole samples (InputError for d < 0 or f_c = ∞ with d > 0)."""
    if not delay_s >= 0:
        raise InputError(f"delay must be ≥ 0 s, got {delay_s}")
    if delay_s == 0:
        return 0
    if math.isinf(rate_hz):
        raise InputError("a delay needs a finite control rate")
    return int(round(delay_s * rate_hz))


def trajectory_key(seed: int, trajectory):
    """fold_in(PRNGKey(seed), trajectory): the key of one trajectory (uint32 (2,)); vmappable in
    the trajectory index. The same for every design and level (common random numbers)."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), trajectory)


def draw_push_times(seed: int, n: int, T: float, window=PUSH_WINDOW) -> np.ndarray:
    """push_time of trajectories 0 … n−1, uniform in (window[0] T, window[1] T) [s], shape (n,)."""
    keys = jax.vmap(lambda i: jax.random.fold_in(trajectory_key(seed, i), _PUSH))(jnp.arange(n))
    u = jax.vmap(lambda k: jax.random.uniform(k, dtype=jnp.float64))(keys)
    return np.asarray(T * (window[0] + (window[1] - window[0]) * u))


def draw_terrain(seed: int, n: int, n_steps: int, H: float) -> np.ndarray:
    """Footfall heights h_k uniform in ±H [m] of trajectories 0 … n−1, shape (n, n_steps); the
    same unit draws for every H (common random numbers)."""
    keys = jax.vmap(lambda i: jax.random.fold_in(trajectory_key(seed, i), _TERRAIN))(jnp.arange(n))
    u = jax.vmap(lambda k: jax.random.uniform(k, (n_steps,), dtype=jnp.float64))(keys)
    return np.asarray(H * (2 * u - 1))


def step_key(key, step):
    """The noise key of one step (0-based) of a trajectory: fold_in(fold_in(key, 3), step)."""
    return jax.random.fold_in(jax.random.fold_in(key, _NOISE), step)


def sample_noise(key_step, sample):
    """The standard normals (n_v1, n_v2, n_τ) of one sample: ``jax.random.normal`` of
    fold_in(key_step, sample) drawn in float32 (half the random bits of float64; noise needs no
    more) and returned as float64, shape (3,)."""
    n = jax.random.normal(jax.random.fold_in(key_step, sample), (3,), dtype=jnp.float32)
    return n.astype(jnp.float64)

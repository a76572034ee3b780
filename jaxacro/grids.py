"""The time grids of the fixed-step rollouts: stage times, node times, equidistribution.

docs/performance.md §1. A rollout integrates on a fixed grid t_0 = 0 < … < t_N = T: uniform, graded
(steps shrinking geometrically towards t = T, where the closed loop gets fast on the
pseudo-passive step) or equidistributing a step density g (h(t) ∝ 1/g(t); de Boor's
equidistribution, ``rollout.equidistributing_density`` measures the g that makes every step's
local error alike). numpy and jnp only: :mod:`jaxacro.rollout` and :mod:`.walking.kernel` build on
this module, and ``rollout`` re-exports its names.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from . import validate as V
from .errors import InputError

__all__ = ["stage_times", "node_times", "check_density", "equidistribute"]


def stage_times(ref, n_steps: int):
    """The 2N+1 RK4 stage times t_k and t_k + h/2 on [0, T] (h = T/N), shape (2N+1,)."""
    n_steps = V.count("n_steps", n_steps)
    return jnp.linspace(0.0, V.number("ref.T", ref.T, positive=True), 2 * n_steps + 1)


def node_times(T, n_steps: int, *, grading: float = 1.0, density=None):
    """The grid t_0 = 0 < t_1 < … < t_N = T of N = ``n_steps`` steps, shape (N+1,).

    Uniform for ``grading`` = 1; otherwise the steps are proportional to the distance to
    t* = T (1 + ε), the point beyond T towards which they shrink (a step size proportional to
    the distance to a nearby singularity keeps every step's error alike):

        t_k = t* (1 − (ε / (1 + ε))^(k/N)),   ε = 1 / (ρ − 1),   ρ = h_0 / h_{N−1} = grading.

    With a ``density`` (M positive numbers on equal cells of t/T) the nodes equidistribute it
    instead (:func:`equidistribute`); ``rollout.node_times(T, cfg)`` takes the three from a
    ``RolloutConfig``.
    """
    T = V.number("T", T, positive=True)
    n = V.count("n_steps", n_steps)
    grading = V.number("grading", grading, lo=1.0, what="a finite number ≥ 1 (1: uniform)")
    if density is not None:
        return (T * jnp.asarray(equidistribute(density, n))).at[-1].set(T)
    if grading == 1.0:
        return jnp.linspace(0.0, T, n + 1)
    eps = 1.0 / (grading ** (n / (n - 1)) - 1.0) if n > 1 else 1.0
    # ρ = ((1 + ε)/ε)^((N−1)/N) between the first and the last step
    u = jnp.arange(n + 1, dtype=jnp.float64) / n
    t = T * (1.0 + eps) * (1.0 - (eps / (1.0 + eps)) ** u)
    return t.at[-1].set(T)


def check_density(density) -> tuple:
    """A step density (``RolloutConfig.density``, ``hybrid``'s grid) as a tuple of floats
    (hashable); InputError unless a non-empty sequence of finite positive numbers."""
    d = V.vector("density", density, what="a non-empty sequence of positive finite numbers")
    if not np.all(d > 0):
        raise InputError(
            "density must be a non-empty sequence of positive finite numbers, got "
            f"{V.show(density)}"
        )
    return tuple(float(v) for v in d)


def equidistribute(density, n: int) -> np.ndarray:
    """The n + 1 points 0 = s_0 < … < s_n = 1 that split ∫ g equally (numpy; trace time).

        ∫_0^{s_k} g = (k/n) ∫_0^1 g,   g piecewise constant on M equal cells (``density``).

    Args:
      density: g on the cells, M positive numbers; n: number of intervals.
    Returns:
      s_k, shape (n + 1,) (docs/performance.md §1).
    """
    g = np.asarray(check_density(density))
    n = V.count("n", n)
    edges = np.linspace(0.0, 1.0, g.size + 1)
    cum = np.concatenate([[0.0], np.cumsum(g)]) / np.sum(g)
    s = np.interp(np.arange(n + 1) / n, cum, edges)
    s[0], s[-1] = 0.0, 1.0
    return s

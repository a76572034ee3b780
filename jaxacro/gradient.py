"""The gradient of a scalar loss over many trajectories with respect to the gain K.

docs/performance.md §4. K has 4 entries and the losses of :mod:`jaxacro.refine` and
``experiments.benchmark`` are means over a batch of rollouts, so two exact modes are open:

* ``"reverse"`` (``jax.value_and_grad``): one backward pass through the rollout's scan, each step
  recomputed from its carry (``jax.checkpoint`` in :mod:`jaxacro.rollout`); its cost does not
  grow with the number of parameters.
* ``"forward"`` (``jax.jacfwd``): the 4 Jacobian-vector products along the basis directions of
  K, vmapped together so that they share one primal pass; it needs no stored or recomputed
  carries, and a failure masked by ``jnp.where`` inside a hybrid rollout (walking) leaves the
  tangents finite, where a reverse pass multiplies 0 by an infinite cotangent
  (docs/walking.md §10).

Both give the same gradient to rounding (tests/lib/test_gradient.py). Which one is faster depends
on how the compiler fuses the tangent arithmetic of the kernel: measured on XLA:CPU
(docs/performance.md §4), reverse mode costs about 6–7 forward batches through RK4 and DOP853,
forward mode about 19 through RK4 and hundreds through DOP853 (the tangents of the
chained stages fuse into large fusions that recompute the primal), so ``"reverse"`` is the
default and forward mode is for where reverse mode fails.
"""

from __future__ import annotations

from collections.abc import Callable

import jax

from . import validate as V
from .errors import InputError

__all__ = ["MODES", "value_and_grad", "grad"]

MODES = ("reverse", "forward")
"""The differentiation modes of :func:`value_and_grad` (the first is the default)."""


def value_and_grad(f: Callable, mode: str = "reverse", has_aux: bool = False) -> Callable:
    """(K, *args) → (f(K, *args), ∂f/∂K): the value and gradient of a scalar f in either mode.

        reverse: ∇f = (∂f/∂K)ᵀ · 1 (one vector-Jacobian product);
        forward: ∇f_i = (∂f/∂K) · e_i, i = 1 … n (n Jacobian-vector products, vmapped).

    Args:
      f: f(K, *args) → a scalar (or (scalar, aux) with ``has_aux``); K an array of a few
        entries (the gain, shape (4,)), differentiated; args passed through.
      mode: ``"reverse"`` or ``"forward"`` (see the module docstring).
      has_aux: whether f returns (value, aux); aux is returned with the value, not
        differentiated.
    Returns:
      g(K, *args) → (value, grad) or ((value, aux), grad), grad of K's shape, as
      ``jax.value_and_grad`` returns them.
    Raises:
      InputError: for an unknown mode.
    """
    if not callable(f):
        raise InputError(f"f must be callable, got {V.show(f)}")
    V.choice("mode", mode, MODES)
    has_aux = V.flag("has_aux", has_aux)
    if mode == "reverse":
        return jax.value_and_grad(f, has_aux=has_aux)

    def vg(K, *args):
        def h(K):
            out = f(K, *args)
            value = out[0] if has_aux else out
            return value, out

        g, out = jax.jacfwd(h, has_aux=True)(K)
        return out, g

    return vg


def grad(f: Callable, mode: str = "reverse") -> Callable:
    """(K, *args) → ∂f/∂K of a scalar f(K, *args), by ``mode`` (:func:`value_and_grad`)."""
    vg = value_and_grad(f, mode)
    return lambda K, *args: vg(K, *args)[1]

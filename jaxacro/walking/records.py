"""The records of a multi-step walk (docs/walking.md): its failure flags, its recorded nodes and
its result. One home for both integrators of the walk, the RK4 rollout (:mod:`.hybrid`) and the
DOP853 kernel (:mod:`.kernel`), which return the same :class:`WalkResult`."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["Flags", "StepNodes", "WalkResult", "scan_steps"]


class Flags(NamedTuple):
    """The step (0-based) at which each failure first happened, −1 if never (int arrays)."""

    fell: jax.Array
    singular: jax.Array
    nonfinite: jax.Array
    no_touchdown: jax.Array
    bad_impact: jax.Array


class StepNodes(NamedTuple):
    """The RK4 nodes of every step (``WalkConfig.record_nodes``), node 0 the post-impact state.

    Fields, shape (N, M + 1) with M = round(t_max · n_per_step):
      tau: the torque τ at the node [Nm] (0 where not active).
      active: the node belongs to the step (before its touchdown, finite, the trajectory alive);
        max(|tau| · active) over a step is ``WalkResult.peak_tau``.
      abs_s: |s(q)| (paper (24)) at the node, controller's model (0 where not active).
    """

    tau: jax.Array
    active: jax.Array
    abs_s: jax.Array


class WalkResult(NamedTuple):
    """One multi-step rollout (batched: a leading batch axis on every field).

    Fields:
      x_plus: post-impact states, x_plus[0] the initial state, shape (N+1, 4).
      t_touchdown: touchdown time of each step on its clock [s], shape (N,).
      peak_tau: max |τ| of each step over the RK4 nodes [Nm], shape (N,).
      scuff: deepest dip of the swing foot below the ground while nearer than step_min (at the
        RK4 nodes) [m], shape (N,).
      landing_depth: how far below the ground the swing foot was when it reached step_min and
        landed there [m] (0 when it touched down on the ground), shape (N,).
      impulse: (F_x, F_y) of each impact [N s], shape (N, 2).
      completed: whether step n ended in a valid impact, shape (N,) bool.
      steps_survived: number of completed steps (int).
      flags: :class:`Flags`.
      nodes: :class:`StepNodes` with ``WalkConfig.record_nodes``, else None.
    Entries of steps after a failure repeat the frozen state (x_plus) or are 0.
    """

    x_plus: jax.Array
    t_touchdown: jax.Array
    peak_tau: jax.Array
    scuff: jax.Array
    landing_depth: jax.Array
    impulse: jax.Array
    completed: jax.Array
    steps_survived: jax.Array
    flags: Flags
    nodes: StepNodes | None = None


def scan_steps(step, x0, n_steps: int, extra0=()):
    """The loop over the steps of one walk, shared by :mod:`.hybrid` and :mod:`.sampled`
    (docs/walking.md §4).

    ``step(x, i, extra, alive) -> (x_next, ok, status, extra_next, outs)`` runs step i from the
    post-impact state x while every earlier step completed (``alive``): ok, whether it ended in a
    valid impact (already ``& alive``); status (5,) bool, the failures it met, in the order of
    :class:`Flags`; extra, the caller's carry; outs, its per-step outputs. A step that does not
    complete keeps x; each flag records the first step that met it.

    Returns:
      (the fields x_plus (N+1, 4), completed (N,), steps_survived and flags of the result, as a
      dict; outs stacked over the N steps; the last extra).
    """

    def body(carry, i):
        x, alive, first, extra = carry
        x_next, ok, status, extra, outs = step(x, i, extra, alive)
        first = jnp.where((first < 0) & status & alive, i, first)
        x_next = jnp.where(ok, x_next, x)
        return (x_next, ok, first, extra), (x_next, ok, outs)

    c0 = (x0, jnp.array(True), jnp.full(5, -1, dtype=jnp.int32), extra0)
    (_, _, first, extra), (xs, oks, outs) = jax.lax.scan(
        body, c0, jnp.arange(n_steps, dtype=jnp.int32)
    )
    walked = {
        "x_plus": jnp.concatenate([x0[None], xs]),
        "completed": oks,
        "steps_survived": jnp.sum(oks.astype(jnp.int32)),
        "flags": Flags(*first),
    }
    return walked, outs, extra

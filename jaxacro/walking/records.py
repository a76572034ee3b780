"""The records of a multi-step walk (docs/walking.md): its failure flags, its recorded nodes and
its result. One home for both integrators of the walk, the RK4 rollout (:mod:`.hybrid`) and the
DOP853 kernel (:mod:`.kernel`), which return the same :class:`WalkResult`."""

from __future__ import annotations

from typing import NamedTuple

import jax

__all__ = ["Flags", "StepNodes", "WalkResult"]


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

"""The two-leg walker (docs/walking.md): its parameters, heel-strike, periodic gait, return map
and the hybrid closed loop over many steps.

Modules: ``walker`` (the compass-gait Acrobot's parameters), ``impact`` (heel-strike, guard and
relabelling), ``gait`` (the periodic gait), ``poincare`` (its return map), ``hybrid`` (the
multi-step RK4 rollout: :func:`walk`, :func:`walk_batch`), ``kernel`` (the adaptive DOP853
kernel of the same loop), ``sampled`` and ``disturbances`` (the sampled-data controller and
what disturbs it), ``cycle`` and ``evidence`` (certificates of the cycle). The public names of
the multi-step rollout are re-exported here, so ``jaxacro.walking.walk(...)`` works as it did
when ``walking`` was one module.
"""

from .hybrid import (
    Flags,
    GaitSignal,
    StepNodes,
    WalkConfig,
    WalkResult,
    controller_torque,
    step_min_of,
    walk,
    walk_batch,
)

__all__ = [
    "GaitSignal",
    "WalkConfig",
    "Flags",
    "WalkResult",
    "StepNodes",
    "walk",
    "walk_batch",
    "controller_torque",
    "step_min_of",
]

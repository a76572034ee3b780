"""The two-leg walker (docs/walking.md): its parameters, heel-strike, periodic gait, return map,
the hybrid closed loop over many steps, the walking study's sweep and its certificates.

Modules: ``walker`` (the compass-gait Acrobot's parameters), ``impact`` (heel-strike, guard and
relabelling), ``gait`` (the periodic gait), ``poincare`` (its return map), ``hybrid`` (the
multi-step RK4 rollout: :func:`walk`, :func:`walk_batch`), ``kernel`` (the adaptive DOP853 kernel
of the same loop), ``sweep`` (starts from δ, perturbed walkers, the chunked and distributed
drivers, :func:`walks`: the walking study in the library), ``certify`` (certified errors across
the impact, docs/saturation.md §10), ``cycle`` and ``evidence`` (certificates of the cycle,
docs/cycle.md), ``sampled`` and ``disturbances`` (the sampled-data controller and what disturbs
it, docs/robustness.md), ``tuning`` (gains tuned for the robustness scorecard that keep their
certificate, docs/robustness.md §4).

The public names below are re-exported here, so ``jaxacro.walking.walk(...)`` works as it did
when ``walking`` was one module; the headline Monte-Carlo in a few calls is in the README.
"""

from .certify import (
    AcrossImpact,
    ScheduledCertificate,
    StepMapCertificate,
    WalkCheck,
    WalkingModel,
    certify_across_impact,
    certify_scheduled,
    certify_step_map,
    walk_check,
    walking_model,
)
from .cycle import CycleCertificate, build_cycle
from .evidence import ProbabilisticCertificate, falsify, probabilistic_certificate
from .gait import DEFAULT_GAIT_A, DEFAULT_GAIT_T, Gait, mu_samples, solve_gait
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
from .sweep import (
    WALK_TOL,
    first_flag,
    initial_states,
    mc_statistics,
    perturbed_plants,
    walk_errors,
    walk_many,
    walk_sweep,
    walks,
)
from .tuning import (
    TUNE,
    Cases,
    RobustLossConfig,
    WalkLossConfig,
    guard_reference,
    robust_loss,
    robust_objective,
    tune,
    walk_loss,
    walking_objective,
)
from .walker import DEFAULT_WALKER, Walker

__all__ = [
    # the walker and its gait
    "Walker",
    "DEFAULT_WALKER",
    "Gait",
    "solve_gait",
    "mu_samples",
    "DEFAULT_GAIT_A",
    "DEFAULT_GAIT_T",
    # the multi-step rollout (walking.hybrid)
    "walk",
    "walk_batch",
    "WalkConfig",
    "WalkResult",
    "Flags",
    "StepNodes",
    "controller_torque",
    "step_min_of",
    "GaitSignal",
    # the study's sweep (walking.sweep)
    "WALK_TOL",
    "initial_states",
    "perturbed_plants",
    "walk_many",
    "walk_sweep",
    "walk_errors",
    "walks",
    "first_flag",
    "mc_statistics",
    # certificates (walking.certify, walking.cycle, walking.evidence)
    "WalkingModel",
    "walking_model",
    "AcrossImpact",
    "certify_across_impact",
    "StepMapCertificate",
    "certify_step_map",
    "ScheduledCertificate",
    "certify_scheduled",
    "WalkCheck",
    "walk_check",
    "CycleCertificate",
    "build_cycle",
    "ProbabilisticCertificate",
    "probabilistic_certificate",
    "falsify",
    # gains tuned on walks: refine's walking objectives (walking.tuning)
    "WalkLossConfig",
    "walk_loss",
    "walking_objective",
    "Cases",
    "RobustLossConfig",
    "robust_loss",
    "guard_reference",
    "robust_objective",
    "TUNE",
    "tune",
]

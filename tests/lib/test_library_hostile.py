"""Hostile input against the library's public functions and types (the validation layer,
``jaxacro.validate``; docs/errors.md).

Table-driven in the optax style: one row a case, (id, call, exception type, a word the message
must hold). The rows are generated from the classes of bad input — wrong types (strings, None,
booleans, objects), wrong shapes (a gain of 3, a 1-D batch, an empty batch), non-finite values,
out-of-range values (negative, zero, physically absurd), the wrong kind of object (an Acrobot
``Params`` where a ``Walker`` is meant, a ``Reference`` where a ``Gait`` is) — applied to every
public function and class. Every refusal must be a ``JaxacroError`` (here the precise subclass)
whose message names the argument.

Then the valid inputs (numpy and JAX scalars, 0-d arrays, lists, float32) and the public
entries under jit and vmap (the layer never forces a traced value).
"""

import ast
import math
import types
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxacro import (
    activeset,
    coords,
    designs,
    distributed,
    errordyn,
    gait,
    gradient,
    impact,
    lmi,
    model,
    montecarlo,
    poincare,
    polytopes,
    reference,
    refine,
    rollout,
    satcert,
    validate,
    walker,
    walking,
)
from jaxacro.errors import (
    InputError,
    JaxacroError,
    PolytopeError,
    ReferenceStepError,
    SolverError,
)
from jaxacro.model import DEFAULT_PARAMS, Params
from jaxacro.walking import certify
from jaxacro.walking.walker import DEFAULT_WALKER, Walker
from tests.support.table1_gains import GAINS

NAN, INF = math.nan, math.inf
K_H2 = np.asarray(GAINS["h2-box"])
I4 = np.eye(4)
NOT_PD = np.diag([1.0, -1.0, 1.0, 1.0])


@pytest.fixture(scope="module")
def c():
    """The shared valid objects: small reference and gait grids keep the module fast."""
    ref = reference.pseudo_passive_step(n_steps=256)
    g = gait.solve_gait(n_steps=256)
    _, mu = reference.mu_samples(ref, 40)
    v = polytopes.box(mu).vertices
    u_max = 2.0 * float(np.max(np.abs(np.asarray(ref.tau))))
    x0 = np.asarray(rollout.initial_state(ref))
    return types.SimpleNamespace(
        p=DEFAULT_PARAMS,
        w=DEFAULT_WALKER,
        ref=ref,
        g=g,
        K=K_H2,
        Kw=np.zeros(4),
        x0=x0,
        x0s=np.stack([x0, x0]),
        gx0=np.asarray(g.x0),
        gx0s=np.stack([np.asarray(g.x0)] * 2),
        mu=mu,
        v=v,
        sat=satcert.saturation_model(ref, u_max),
        J=satcert.initial_error_map(ref),
        sample=montecarlo.draw(4, 0),
        cfg=rollout.RolloutConfig(n_steps=32),
        wcfg=walking.WalkConfig(n_per_step=32, max_steps=1),
        objective=refine.Objective.one_step(DEFAULT_PARAMS, ref, refine.LossConfig(n_steps=16)),
        projector=types.SimpleNamespace(certify=None, project=None),  # passes the duck check
    )


# ---------------------------------------------------------------------------------------------
# The classes of bad input, as (label, value)

BAD_NUMBER = [
    ("str", "1"),
    ("None", None),
    ("bool", True),
    ("nan", NAN),
    ("inf", INF),
    ("list", [1.0]),
    ("object", object()),
]
BAD_POSITIVE = BAD_NUMBER + [("zero", 0.0), ("negative", -1.0)]
BAD_COUNT = [("zero", 0), ("negative", -3), ("float", 2.5), ("str", "8"), ("bool", True)]
BAD_VEC4 = [
    ("len3", [1.0, 2.0, 3.0]),
    ("nan", [NAN, 0.0, 0.0, 0.0]),
    ("inf", np.array([0.0, INF, 0.0, 0.0])),
    ("str", "abcd"),
    ("None", None),
    ("2d", np.ones((2, 4))),
    ("bool", np.ones(4, bool)),
]
BAD_BATCH4 = [
    ("1d", np.zeros(4)),
    ("empty", np.zeros((0, 4))),
    ("nan", np.full((2, 4), NAN)),
    ("cols3", np.zeros((2, 3))),
    ("str", "x0s"),
]


def rows_for(prefix, values, call, exc, word):
    """One row per bad value: call(c, value) must raise exc naming ``word``."""
    return [
        pytest.param(lambda c, v=v: call(c, v), exc, word, id=f"{prefix}-{label}")
        for label, v in values
    ]


def row(rid, call, exc, word):
    return pytest.param(call, exc, word, id=rid)


ROWS = []

# --- walker.Walker and its functions -------------------------------------------------------
for f in ("m", "l", "b", "I_c", "m_H", "g"):
    bad = BAD_NUMBER + ([("negative", -1.0)] if f in ("I_c", "m_H") else [("zero", 0.0)])
    ROWS += rows_for(
        f"Walker-{f}", bad, lambda c, v, f=f: DEFAULT_WALKER.replace(**{f: v}), InputError, f
    )
ROWS += [
    row(
        "Walker-tiny",
        lambda c: Walker(m=1.0, l=1e-300, b=1e-300, I_c=0.0, m_H=1.0),
        InputError,
        "l",
    ),
    row("Walker-huge", lambda c: DEFAULT_WALKER.replace(m=1e300), InputError, "m"),
    row("Walker-b>l", lambda c: DEFAULT_WALKER.replace(b=0.3), InputError, "b"),
    row(
        "Walker-singular",
        lambda c: Walker(m=1.0, l=1.0, b=1.0, I_c=0.0, m_H=0.0),
        InputError,
        "singular",
    ),
    row("Walker-from_dict", lambda c: Walker.from_dict({"m": 1.0}), InputError, "missing"),
    row(
        "Walker-array-shapes",
        lambda c: DEFAULT_WALKER.replace(m=np.ones(2), l=np.full(3, 0.25)),
        InputError,
        "shape",
    ),
    row(
        "positions-Params",
        lambda c: walker.positions(DEFAULT_PARAMS, jnp.zeros(2)),
        InputError,
        "Walker",
    ),
    row("positions-q-str", lambda c: walker.positions(c.w, "q"), InputError, "q"),
    row(
        "swing_foot-Params",
        lambda c: walker.swing_foot(DEFAULT_PARAMS, jnp.zeros(2)),
        InputError,
        "Walker",
    ),
]

# --- model ---------------------------------------------------------------------------------
ROWS += rows_for(
    "Params-m1", BAD_POSITIVE, lambda c, v: DEFAULT_PARAMS.replace(m1=v), InputError, "m1"
)
ROWS += [
    row("Params-l2-tiny", lambda c: DEFAULT_PARAMS.replace(l2=1e-300), InputError, "l2"),
    row(
        "Params-from_dict-bool",
        lambda c: Params.from_dict({**DEFAULT_PARAMS.to_dict(), "m1": True}),
        InputError,
        "m1",
    ),
    row(
        "Params-from_json-missing",
        lambda c: Params.from_json("/nonexistent.json"),
        InputError,
        "not found",
    ),
    row("theta-object", lambda c: model.theta(object()), InputError, "Params"),
    row("theta-None", lambda c: model.theta(None), InputError, "Params"),
    row("dynamics-x3", lambda c: model.dynamics(c.p, jnp.zeros(3), 0.0), InputError, "x"),
    row(
        "dynamics-model-str", lambda c: model.dynamics("p", jnp.zeros(4), 0.0), InputError, "model"
    ),
    row("energy-x-str", lambda c: model.energy(c.p, "x"), InputError, "x"),
    row("mass_matrix-model", lambda c: model.mass_matrix([1.0], jnp.zeros(2)), InputError, "model"),
    row(
        "coords.to_xi-model", lambda c: coords.to_xi({"m1": 1.0}, jnp.zeros(4)), InputError, "model"
    ),
    row("errordyn.mu-model", lambda c: errordyn.mu(3.0, jnp.zeros(4)), InputError, "model"),
]

# --- reference -----------------------------------------------------------------------------
ROWS += rows_for(
    "pseudo_passive_step-a",
    BAD_POSITIVE + [("big", 1.0)],
    lambda c, v: reference.pseudo_passive_step(a=v),
    ReferenceStepError,
    "a",
)
ROWS += rows_for(
    "pseudo_passive_step-T",
    BAD_POSITIVE,
    lambda c, v: reference.pseudo_passive_step(T=v),
    ReferenceStepError,
    "T",
)
ROWS += rows_for(
    "pseudo_passive_step-n_steps",
    BAD_COUNT + [("small", 8)],
    lambda c, v: reference.pseudo_passive_step(n_steps=v),
    ReferenceStepError,
    "n_steps",
)
ROWS += [
    row(
        "pseudo_passive_step-params",
        lambda c: reference.pseudo_passive_step("p"),
        InputError,
        "params",
    ),
    row(
        "pseudo_passive_step-tol",
        lambda c: reference.pseudo_passive_step(tol=-1.0),
        ReferenceStepError,
        "tol",
    ),
    row(
        "pseudo_passive_step-max_iter",
        lambda c: reference.pseudo_passive_step(max_iter=0),
        ReferenceStepError,
        "max_iter",
    ),
    row("reference.mu_samples-n", lambda c: reference.mu_samples(c.ref, 1), InputError, "n"),
    row("reference.mu_samples-ref", lambda c: reference.mu_samples(c.g), InputError, "ref"),
    row("reference_state-ref", lambda c: reference.reference_state("ref", 0.0), InputError, "ref"),
    row("reference_state-t", lambda c: reference.reference_state(c.ref, "0"), InputError, "t"),
    row("reference_xi-t-nan", lambda c: reference.reference_xi(c.ref, NAN), InputError, "t"),
    row("reference_torque-ref", lambda c: reference.reference_torque(c.g, 0.0), InputError, "ref"),
]

# --- gait ----------------------------------------------------------------------------------
ROWS += rows_for(
    "solve_gait-a", BAD_POSITIVE, lambda c, v: gait.solve_gait(a=v), ReferenceStepError, "a"
)
ROWS += rows_for(
    "solve_gait-T", BAD_POSITIVE, lambda c, v: gait.solve_gait(T=v), ReferenceStepError, "T"
)
ROWS += rows_for(
    "solve_gait-degree",
    BAD_COUNT,
    lambda c, v: gait.solve_gait(degree=v),
    ReferenceStepError,
    "degree",
)
ROWS += [
    row("solve_gait-Params", lambda c: gait.solve_gait(DEFAULT_PARAMS), InputError, "Walker"),
    row("solve_gait-n_steps", lambda c: gait.solve_gait(n_steps=0), ReferenceStepError, "n_steps"),
    row("solve_gait-ext", lambda c: gait.solve_gait(ext=-1.0), ReferenceStepError, "ext"),
    row("solve_gait-ext-nan", lambda c: gait.solve_gait(ext=NAN), ReferenceStepError, "ext"),
    row("solve_gait-tol", lambda c: gait.solve_gait(tol=0.0), ReferenceStepError, "tol"),
    row(
        "solve_gait-max_iter", lambda c: gait.solve_gait(max_iter=0), ReferenceStepError, "max_iter"
    ),
    row("gait_state-g", lambda c: gait.gait_state(c.ref, 0.0), InputError, "Gait"),
    row("gait_state-t-str", lambda c: gait.gait_state(c.g, "0"), InputError, "t"),
    row("gait_state-t-None", lambda c: gait.gait_state(c.g, None), InputError, "t"),
    row("gait_xi-t-nan", lambda c: gait.gait_xi(c.g, NAN), InputError, "t"),
    row("gait_torque-g", lambda c: gait.gait_torque(None, 0.0), InputError, "Gait"),
    row("gait.mu_samples-n", lambda c: gait.mu_samples(c.g, 1), InputError, "n"),
    row("gait.mu_samples-g", lambda c: gait.mu_samples(c.ref), InputError, "Gait"),
    row("step_index-g", lambda c: gait.step_index(c.ref), InputError, "Gait"),
    row("diagnostics-g", lambda c: gait.diagnostics("g"), InputError, "Gait"),
]

# --- rollout -------------------------------------------------------------------------------
ROWS += rows_for(
    "RolloutConfig-n_steps",
    BAD_COUNT + [("None", None)],
    lambda c, v: rollout.RolloutConfig(n_steps=v),
    InputError,
    "n_steps",
)
ROWS += rows_for(
    "RolloutConfig-s_min",
    BAD_POSITIVE,
    lambda c, v: rollout.RolloutConfig(s_min=v),
    InputError,
    "s_min",
)
ROWS += [
    row(
        "RolloutConfig-locate_switches",
        lambda c: rollout.RolloutConfig(locate_switches=1),
        InputError,
        "locate_switches",
    ),
    row(
        "RolloutConfig-method", lambda c: rollout.RolloutConfig(method="rk5"), InputError, "method"
    ),
    row(
        "RolloutConfig-method-list",
        lambda c: rollout.RolloutConfig(method=["rk4"]),
        InputError,
        "method",
    ),
    row(
        "RolloutConfig-grading", lambda c: rollout.RolloutConfig(grading=0.5), InputError, "grading"
    ),
    row(
        "RolloutConfig-grading-nan",
        lambda c: rollout.RolloutConfig(grading=NAN),
        InputError,
        "grading",
    ),
    row(
        "RolloutConfig-grading-bool",
        lambda c: rollout.RolloutConfig(grading=True),
        InputError,
        "grading",
    ),
    row(
        "RolloutConfig-density-empty",
        lambda c: rollout.RolloutConfig(density=()),
        InputError,
        "density",
    ),
    row(
        "RolloutConfig-density-neg",
        lambda c: rollout.RolloutConfig(density=(1.0, -1.0)),
        InputError,
        "density",
    ),
    row(
        "RolloutConfig-density-str",
        lambda c: rollout.RolloutConfig(density="ab"),
        InputError,
        "density",
    ),
    row(
        "RolloutConfig-density+grading",
        lambda c: rollout.RolloutConfig(density=(1.0, 2.0), grading=2.0),
        InputError,
        "density",
    ),
]


def _roll(c, **kw):
    args = dict(plant=c.p, ref=c.ref, K=c.K, x0=c.x0)
    opts = dict(cfg=c.cfg)
    for k, v in kw.items():
        (args if k in args else opts)[k] = v
    return rollout.rollout(args["plant"], args["ref"], args["K"], args["x0"], **opts)


def _roll_batch(c, **kw):
    args = dict(plant=c.p, ref=c.ref, K=c.K, x0s=c.x0s)
    opts = dict(cfg=c.cfg)
    for k, v in kw.items():
        (args if k in args else opts)[k] = v
    return rollout.rollout_batch(args["plant"], args["ref"], args["K"], args["x0s"], **opts)


ROWS += rows_for("rollout-K", BAD_VEC4, lambda c, v: _roll(c, K=v), InputError, "K")
ROWS += rows_for("rollout-x0", BAD_VEC4, lambda c, v: _roll(c, x0=v), InputError, "x0")
ROWS += rows_for(
    "rollout-u_max",
    [b for b in BAD_POSITIVE if b[0] != "None"],
    lambda c, v: _roll(c, u_max=v),
    InputError,
    "u_max",
)
ROWS += rows_for(
    "rollout_batch-x0s", BAD_BATCH4, lambda c, v: _roll_batch(c, x0s=v), InputError, "x0s"
)
ROWS += [
    row("rollout-plant-str", lambda c: _roll(c, plant="p"), InputError, "plant"),
    row("rollout-ref-str", lambda c: _roll(c, ref="ref"), InputError, "ref"),
    row("rollout-cfg-dict", lambda c: _roll(c, cfg={"n_steps": 8}), InputError, "cfg"),
    row("rollout-save", lambda c: _roll(c, save="all"), InputError, "save"),
    row("rollout-ctrl", lambda c: _roll(c, ctrl="ctrl"), InputError, "ctrl"),
    row("rollout_batch-chunk-0", lambda c: _roll_batch(c, chunk=0), InputError, "chunk"),
    row("rollout_batch-chunk-float", lambda c: _roll_batch(c, chunk=2.5), InputError, "chunk"),
    row(
        "rollout_batch-batch_plant-no-ctrl",
        lambda c: _roll_batch(c, batch_plant=True),
        InputError,
        "ctrl",
    ),
    row(
        "rollout_batch-batch_plant-str",
        lambda c: _roll_batch(c, batch_plant="yes"),
        InputError,
        "batch_plant",
    ),
    row("control-x", lambda c: rollout.control(c.p, [1.0, 2.0], np.zeros(4), c.K), InputError, "x"),
    row("control-ctrl", lambda c: rollout.control("p", c.x0, np.zeros(4), c.K), InputError, "ctrl"),
    row(
        "control-u_max",
        lambda c: rollout.control(c.p, c.x0, np.zeros(4), c.K, u_max=-5.0),
        InputError,
        "u_max",
    ),
    row(
        "closed_loop_field-K",
        lambda c: rollout.closed_loop_field(c.p, c.x0, np.zeros(4), [1]),
        InputError,
        "K",
    ),
    row(
        "closed_loop_field-w_ref",
        lambda c: rollout.closed_loop_field(c.p, c.x0, np.zeros(4), c.K, w_ref="0"),
        InputError,
        "w_ref",
    ),
    row(
        "closed_loop-s_min",
        lambda c: rollout.closed_loop(model.theta(c.p), jnp.asarray(c.K), s_min=-1.0),
        InputError,
        "s_min",
    ),
    row("stage_times-n_steps", lambda c: rollout.stage_times(c.ref, 0), InputError, "n_steps"),
    row("node_times-T", lambda c: rollout.node_times(-1.0, c.cfg), InputError, "T"),
    row("node_times-cfg", lambda c: rollout.node_times(1.0, "cfg"), InputError, "cfg"),
    row("equidistribute-n", lambda c: rollout.equidistribute([1.0, 2.0], 0), InputError, "n"),
    row("equidistribute-density", lambda c: rollout.equidistribute([], 4), InputError, "density"),
    row(
        "initial_state-delta",
        lambda c: rollout.initial_state(c.ref, [0.1, 0.2, 0.3]),
        InputError,
        "delta",
    ),
    row("initial_state-ref", lambda c: rollout.initial_state("ref"), InputError, "ref"),
    row("tracks-rho", lambda c: rollout.tracks(False, 1.0, 1.0, rho=-1.0), InputError, "rho"),
    row(
        "equidistributing_density-method",
        lambda c: rollout.equidistributing_density(c.p, c.ref, c.K, c.x0s, method="x"),
        InputError,
        "method",
    ),
    row(
        "equidistributing_density-sub",
        lambda c: rollout.equidistributing_density(c.p, c.ref, c.K, c.x0s, sub=1),
        InputError,
        "sub",
    ),
    row(
        "equidistributing_density-x0s",
        lambda c: rollout.equidistributing_density(c.p, c.ref, c.K, c.x0),
        InputError,
        "x0s",
    ),
]

# --- walking -------------------------------------------------------------------------------
ROWS += rows_for(
    "WalkConfig-n_per_step",
    BAD_COUNT,
    lambda c, v: walking.WalkConfig(n_per_step=v),
    InputError,
    "n_per_step",
)
ROWS += rows_for(
    "WalkConfig-max_steps",
    BAD_COUNT,
    lambda c, v: walking.WalkConfig(max_steps=v),
    InputError,
    "max_steps",
)
ROWS += rows_for(
    "WalkConfig-t_max",
    BAD_NUMBER + [("one", 1.0), ("half", 0.5)],
    lambda c, v: walking.WalkConfig(t_max=v),
    InputError,
    "t_max",
)
ROWS += rows_for(
    "WalkConfig-s_min",
    BAD_NUMBER + [("negative", -1e-3)],
    lambda c, v: walking.WalkConfig(s_min=v),
    InputError,
    "s_min",
)
ROWS += [
    row(
        "WalkConfig-record_nodes",
        lambda c: walking.WalkConfig(record_nodes="yes"),
        InputError,
        "record_nodes",
    )
]


def _walk(c, **kw):
    a = dict(g=c.g, K=c.Kw, x0=c.gx0, u_max=None, cfg=c.wcfg, plant=None)
    a.update(kw)
    return walking.walk(**a)


def _walk_batch(c, **kw):
    a = dict(g=c.g, K=c.Kw, x0s=c.gx0s, u_max=None, cfg=c.wcfg, plants=None)
    a.update(kw)
    return walking.walk_batch(**a)


ROWS += rows_for("walk-K", BAD_VEC4, lambda c, v: _walk(c, K=v), InputError, "K")
ROWS += rows_for("walk-x0", BAD_VEC4, lambda c, v: _walk(c, x0=v), InputError, "x0")
ROWS += rows_for(
    "walk-u_max",
    [b for b in BAD_POSITIVE if b[0] != "None"],
    lambda c, v: _walk(c, u_max=v),
    InputError,
    "u_max",
)
ROWS += rows_for(
    "walk_batch-x0s", BAD_BATCH4, lambda c, v: _walk_batch(c, x0s=v), InputError, "x0s"
)
ROWS += [
    row("walk-g-Reference", lambda c: _walk(c, g=c.ref), InputError, "Gait"),
    row("walk-g-None", lambda c: _walk(c, g=None), InputError, "Gait"),
    row("walk-cfg-dict", lambda c: _walk(c, cfg={"max_steps": 1}), InputError, "cfg"),
    row("walk-plant-Params", lambda c: _walk(c, plant=DEFAULT_PARAMS), InputError, "Walker"),
    row(
        "walk_batch-plants-Params",
        lambda c: _walk_batch(c, plants=DEFAULT_PARAMS),
        InputError,
        "Walker",
    ),
    row(
        "walk_batch-plants-shape",
        lambda c: _walk_batch(
            c, plants=c.w.replace(m=np.ones(3), l=np.full(3, 0.25), b=np.full(3, 0.125))
        ),
        InputError,
        "plants",
    ),
    row("walk_batch-K", lambda c: _walk_batch(c, K=np.zeros(3)), InputError, "K"),
    row(
        "controller_torque-g",
        lambda c: walking.controller_torque(c.ref, c.Kw, c.gx0, 0.0, 1.0),
        InputError,
        "Gait",
    ),
    row(
        "controller_torque-K",
        lambda c: walking.controller_torque(c.g, [1.0], c.gx0, 0.0, 1.0),
        InputError,
        "K",
    ),
    row(
        "controller_torque-u_max",
        lambda c: walking.controller_torque(c.g, c.Kw, c.gx0, 0.0, -1.0),
        InputError,
        "u_max",
    ),
]

# --- impact --------------------------------------------------------------------------------
ROWS += [
    row("impact-Params", lambda c: impact.impact(DEFAULT_PARAMS, c.gx0), InputError, "Walker"),
    row("impact-x3", lambda c: impact.impact(c.w, [1.0, 2.0, 3.0]), InputError, "x_minus"),
    row("impact-nan", lambda c: impact.impact(c.w, np.full(4, NAN)), InputError, "x_minus"),
    row("impact_full-str", lambda c: impact.impact_full(c.w, "x"), InputError, "x_minus"),
    row(
        "extended_mass_matrix-q",
        lambda c: impact.extended_mass_matrix(c.w, np.zeros(3)),
        InputError,
        "q",
    ),
    row(
        "swing_foot_jacobian-Params",
        lambda c: impact.swing_foot_jacobian(DEFAULT_PARAMS, np.zeros(2)),
        InputError,
        "Walker",
    ),
    row(
        "swing_height-Params",
        lambda c: impact.swing_height(DEFAULT_PARAMS, np.zeros(2)),
        InputError,
        "Walker",
    ),
    row("swing_ahead-str", lambda c: impact.swing_ahead("w", np.zeros(2)), InputError, "Walker"),
    row("guard-Params", lambda c: impact.guard(DEFAULT_PARAMS, c.gx0), InputError, "Walker"),
    row("relabel-x3", lambda c: impact.relabel(np.zeros(3)), InputError, "x"),
    row(
        "locate_touchdown-h",
        lambda c: impact.locate_touchdown(c.w, c.gx0, c.gx0, c.gx0, c.gx0, 0.0, -1.0),
        InputError,
        "h",
    ),
    row(
        "locate_touchdown-newton_iters",
        lambda c: impact.locate_touchdown(
            c.w, c.gx0, c.gx0, c.gx0, c.gx0, 0.0, 0.01, newton_iters=-1
        ),
        InputError,
        "newton_iters",
    ),
]

# --- poincare ------------------------------------------------------------------------------
ROWS += [
    row("return_map-g", lambda c: poincare.return_map(c.ref, c.Kw, c.gx0), InputError, "Gait"),
    row("return_map-K", lambda c: poincare.return_map(c.g, np.zeros(3), c.gx0), InputError, "K"),
    row(
        "return_map-x_plus",
        lambda c: poincare.return_map(c.g, c.Kw, np.full(4, NAN)),
        InputError,
        "x_plus",
    ),
    row(
        "return_map-n_steps-neg",
        lambda c: poincare.return_map(c.g, c.Kw, c.gx0, n_steps=-8),
        InputError,
        "n_steps",
    ),
    row(
        "return_map-n_steps-float",
        lambda c: poincare.return_map(c.g, c.Kw, c.gx0, 2.5),
        InputError,
        "n_steps",
    ),
    row(
        "return_map-newton_iters",
        lambda c: poincare.return_map(c.g, c.Kw, c.gx0, newton_iters=-1),
        InputError,
        "newton_iters",
    ),
    row(
        "jacobian_autodiff-n_steps",
        lambda c: poincare.jacobian_autodiff(c.g, c.Kw, -4),
        InputError,
        "n_steps",
    ),
    row("jacobian_fd-eps", lambda c: poincare.jacobian_fd(c.g, c.Kw, eps=-1e-6), InputError, "eps"),
    row(
        "jacobian_fd-eps-zero",
        lambda c: poincare.jacobian_fd(c.g, c.Kw, eps=0.0),
        InputError,
        "eps",
    ),
    row(
        "jacobian_linear-n_steps",
        lambda c: poincare.jacobian_linear(c.g, c.Kw, -1),
        InputError,
        "n_steps",
    ),
    row("xi_jacobian-x", lambda c: poincare.xi_jacobian(c.g, np.zeros(2)), InputError, "x"),
    row("spectrum-nonsquare", lambda c: poincare.spectrum(np.ones((2, 3))), InputError, "M"),
    row("spectrum-str", lambda c: poincare.spectrum("M"), InputError, "M"),
    row("poincare-eps-nan", lambda c: poincare.poincare(c.g, c.Kw, eps=NAN), InputError, "eps"),
    row(
        "poincare-n_steps-neg",
        lambda c: poincare.poincare(c.g, c.Kw, n_steps=-16),
        InputError,
        "n_steps",
    ),
    row("poincare-g", lambda c: poincare.poincare("g", c.Kw), InputError, "Gait"),
    row(
        "poincare.closed_loop_field-K",
        lambda c: poincare.closed_loop_field(c.g, [1.0, 2.0]),
        InputError,
        "K",
    ),
]

# --- montecarlo ----------------------------------------------------------------------------
ROWS += rows_for("draw-n", BAD_COUNT, lambda c, v: montecarlo.draw(v, 0), InputError, "n")
ROWS += rows_for(
    "draw-seed",
    [("str", "1"), ("float", 1.5), ("negative", -1), ("bool", True), ("None", None)],
    lambda c, v: montecarlo.draw(4, v),
    InputError,
    "seed",
)
ROWS += [
    row("draw-dq_span", lambda c: montecarlo.draw(4, 0, dq_span=-0.1), InputError, "dq_span"),
    row("draw-dq_span-nan", lambda c: montecarlo.draw(4, 0, dq_span=NAN), InputError, "dq_span"),
    row("draw-q_span-str", lambda c: montecarlo.draw(4, 0, q_span="0"), InputError, "q_span"),
    row("draw-mismatch", lambda c: montecarlo.draw(4, 0, mismatch=0.5), InputError, "mismatch"),
    row(
        "initial_states-sample",
        lambda c: montecarlo.initial_states(c.ref, "s"),
        InputError,
        "sample",
    ),
    row(
        "initial_states-ref", lambda c: montecarlo.initial_states(c.g, c.sample), InputError, "ref"
    ),
    row(
        "perturbed_params-shape",
        lambda c: montecarlo.perturbed_params(c.p, np.ones((3, 2))),
        InputError,
        "plant_rel",
    ),
    row(
        "perturbed_params-Walker",
        lambda c: montecarlo.perturbed_params(c.w, np.zeros((3, len(montecarlo.PERTURBED_FIELDS)))),
        InputError,
        "nominal",
    ),
    row(
        "evaluate-chunk",
        lambda c: montecarlo.evaluate(c.p, c.ref, c.K, c.sample, chunk=0),
        InputError,
        "chunk",
    ),
    row(
        "evaluate-rho",
        lambda c: montecarlo.evaluate(c.p, c.ref, c.K, c.sample, rho=-1.0),
        InputError,
        "rho",
    ),
    row(
        "evaluate-K", lambda c: montecarlo.evaluate(c.p, c.ref, c.K[:3], c.sample), InputError, "K"
    ),
    row(
        "evaluate-u_max",
        lambda c: montecarlo.evaluate(c.p, c.ref, c.K, c.sample, u_max=-1.0),
        InputError,
        "u_max",
    ),
    row(
        "evaluate-sample",
        lambda c: montecarlo.evaluate(c.p, c.ref, c.K, (1, 2)),
        InputError,
        "sample",
    ),
    row(
        "evaluate-plant",
        lambda c: montecarlo.evaluate(c.w, c.ref, c.K, c.sample),
        InputError,
        "plant",
    ),
    row("statistics-o", lambda c: montecarlo.statistics("o"), InputError, "Outcome"),
]

# --- designs -------------------------------------------------------------------------------
ROWS += [
    row("designs.get-unknown", lambda c: designs.get("nope"), InputError, "design"),
    row("designs.get-list", lambda c: designs.get(["box"]), InputError, "design"),
    row(
        "designs.polytope-unknown", lambda c: designs.polytope("cube", c.mu), InputError, "polytope"
    ),
    row("designs.polytope-list", lambda c: designs.polytope(["box"], c.mu), InputError, "polytope"),
    row("designs.solve-unknown", lambda c: designs.solve("nope", c.v), InputError, "design"),
    row("designs.build-mu", lambda c: designs.build("box", "mu"), InputError, "mu_samples"),
    row(
        "designs.build-mu-shape",
        lambda c: designs.build("box", np.ones((5, 2))),
        InputError,
        "mu_samples",
    ),
    row("designs.build_all-str", lambda c: designs.build_all("box", c.mu), InputError, "names_"),
    row("designs.gains-str", lambda c: designs.gains("box", c.ref), InputError, "names_"),
    row("designs.gain-ref", lambda c: designs.gain("box", "ref"), InputError, "ref_or_params"),
    row(
        "designs.gain-n_samples",
        lambda c: designs.gain("box", c.ref, n_samples=1),
        InputError,
        "n_samples",
    ),
]

# --- polytopes -----------------------------------------------------------------------------
ROWS += rows_for(
    "box-mu",
    [
        ("str", "mu"),
        ("None", None),
        ("nan", np.full((5, 3), NAN)),
        ("cols2", np.ones((5, 2))),
        ("rows3", np.ones((3, 3))),
    ],
    lambda c, v: polytopes.box(v),
    PolytopeError,
    "mu_samples",
)
ROWS += [
    row("box-degenerate", lambda c: polytopes.box(np.zeros((6, 3))), PolytopeError, "degenerate"),
    row(
        "hull-coplanar",
        lambda c: polytopes.hull(np.c_[np.random.default_rng(0).random((8, 2)), np.zeros(8)]),
        PolytopeError,
        "coplanar",
    ),
    row(
        "prism-half_width",
        lambda c: polytopes.prism(c.mu, half_width=-1.0),
        PolytopeError,
        "half_width",
    ),
    row(
        "prism-half_width-str",
        lambda c: polytopes.prism(c.mu, half_width="a"),
        PolytopeError,
        "half_width",
    ),
    row("prism-max_iter", lambda c: polytopes.prism(c.mu, max_iter=0), PolytopeError, "max_iter"),
    row(
        "prism-normalised",
        lambda c: polytopes.prism(c.mu, normalised="yes"),
        InputError,
        "normalised",
    ),
    row("contains-points", lambda c: polytopes.contains(c.v, "p"), PolytopeError, "points"),
    row(
        "contains-points-shape",
        lambda c: polytopes.contains(c.v, np.ones((2, 2))),
        PolytopeError,
        "points",
    ),
    row("contains-rtol", lambda c: polytopes.contains(c.v, c.mu, rtol=-1.0), PolytopeError, "rtol"),
    row(
        "contains-vertices",
        lambda c: polytopes.contains(np.ones((2, 3)), c.mu),
        PolytopeError,
        "vertices",
    ),
]

# --- lmi -----------------------------------------------------------------------------------
ROWS += rows_for(
    "h2-vertices",
    [
        ("str", "v"),
        ("None", None),
        ("nan", np.full((4, 3), NAN)),
        ("cols2", np.ones((4, 2))),
        ("empty", np.zeros((0, 3))),
    ],
    lambda c, v: lmi.h2(v),
    InputError,
    "vertices",
)
ROWS += rows_for("h2-wu", BAD_POSITIVE, lambda c, v: lmi.h2(c.v, wu=v), InputError, "wu")
ROWS += [
    row("h2-wx-neg", lambda c: lmi.h2(c.v, wx=-I4), InputError, "wx"),
    row("h2-wx-shape", lambda c: lmi.h2(c.v, wx=np.eye(3)), InputError, "wx"),
    row("h2-max_passes", lambda c: lmi.h2(c.v, max_passes=0), InputError, "max_passes"),
    row("h2-ktol", lambda c: lmi.h2(c.v, ktol=0.0), InputError, "ktol"),
    row("h2-solver_opts", lambda c: lmi.h2(c.v, solver_opts="fast"), InputError, "solver_opts"),
    row(
        "quadratic_stabilisation-objective",
        lambda c: lmi.quadratic_stabilisation(c.v, objective="x"),
        InputError,
        "objective",
    ),
    row(
        "quadratic_stabilisation-scale",
        lambda c: lmi.quadratic_stabilisation(c.v, scale=0.0),
        InputError,
        "scale",
    ),
    row(
        "quadratic_stabilisation-margin",
        lambda c: lmi.quadratic_stabilisation(c.v, margin=NAN),
        InputError,
        "margin",
    ),
    row("certify-K3", lambda c: lmi.certify(c.K[:3], c.v, Q=I4), InputError, "K"),
    row("certify-K-None", lambda c: lmi.certify(None, c.v, Q=I4), InputError, "K"),
    row("certify-neither", lambda c: lmi.certify(c.K, c.v), InputError, "Q or P"),
    row("certify-Q-nan", lambda c: lmi.certify(c.K, c.v, Q=np.full((4, 4), NAN)), InputError, "Q"),
    row("certify-vertices", lambda c: lmi.certify(c.K, "v", Q=I4), InputError, "vertices"),
    row(
        "certify-samples",
        lambda c: lmi.certify(c.K, c.v, samples=np.ones((2, 2)), Q=I4),
        InputError,
        "vertices",
    ),
    row("lyapunov_for_gain-K", lambda c: lmi.lyapunov_for_gain([1.0], c.v), InputError, "K"),
    row(
        "lyapunov_for_gain-max_passes",
        lambda c: lmi.lyapunov_for_gain(c.K, c.v, max_passes=0),
        InputError,
        "max_passes",
    ),
    row("lqr-A", lambda c: lmi.lqr(np.ones((3, 3))), InputError, "A"),
    row("lqr-wu", lambda c: lmi.lqr(-I4, wu=-1.0), InputError, "wu"),
    row("polish_h2-res", lambda c: lmi.polish_h2("res", c.v), InputError, "res"),
    row("Projector-Q0", lambda c: lmi.Projector(c.v, np.eye(3), np.ones(4)), InputError, "Q0"),
    row(
        "Projector-margin",
        lambda c: lmi.Projector(c.v, I4, np.ones(4), margin=0.0),
        InputError,
        "margin",
    ),
    row(
        "Projector-q_min",
        lambda c: lmi.Projector(c.v, I4, np.ones(4), q_min=-1.0),
        InputError,
        "q_min",
    ),
    row("Projector-Y0", lambda c: lmi.Projector(c.v, I4, [1.0, NAN, 0.0, 0.0]), InputError, "Y0"),
]

# --- activeset -----------------------------------------------------------------------------
ROWS += [
    row(
        "vertex_residuals-Q",
        lambda c: activeset.vertex_residuals(np.eye(3), np.ones(4), c.v),
        InputError,
        "Q",
    ),
    row(
        "vertex_residuals-Q-notpd",
        lambda c: activeset.vertex_residuals(NOT_PD, np.ones(4), c.v),
        InputError,
        "Q",
    ),
    row(
        "vertex_residuals-Y",
        lambda c: activeset.vertex_residuals(I4, np.ones(3), c.v),
        InputError,
        "Y",
    ),
    row(
        "vertex_residuals-rhs",
        lambda c: activeset.vertex_residuals(I4, np.ones(4), c.v, "1"),
        InputError,
        "rhs",
    ),
    row(
        "vertex_residuals-vertices",
        lambda c: activeset.vertex_residuals(I4, np.ones(4), "v"),
        InputError,
        "vertices",
    ),
    row("seed_vertices-n", lambda c: activeset.seed_vertices(c.v, n=0), InputError, "n"),
    row(
        "seed_vertices-vertices",
        lambda c: activeset.seed_vertices(np.ones(3)),
        InputError,
        "vertices",
    ),
    row("activeset.h2-wu", lambda c: activeset.h2(c.v, wu=0.0), InputError, "wu"),
    row("activeset.h2-add", lambda c: activeset.h2(c.v, add=0), InputError, "add"),
    row("activeset.h2-tol", lambda c: activeset.h2(c.v, tol=-1.0), InputError, "tol"),
    row("activeset.h2-seed-empty", lambda c: activeset.h2(c.v, seed=[]), InputError, "seed"),
    row("activeset.h2-seed-range", lambda c: activeset.h2(c.v, seed=[999]), InputError, "seed"),
    row("activeset.h2-seed-float", lambda c: activeset.h2(c.v, seed=[0.5]), InputError, "seed"),
    row(
        "quadratic_min_norm-scale",
        lambda c: activeset.quadratic_min_norm(c.v, scale=0.0),
        InputError,
        "scale",
    ),
    row("conic_solve-c", lambda c: activeset.conic_solve("c", []), InputError, "c"),
    row(
        "ActiveSetProjector-Q0",
        lambda c: activeset.ActiveSetProjector(c.v, np.eye(3), np.ones(4)),
        InputError,
        "Q0",
    ),
    row(
        "ActiveSetProjector-margin",
        lambda c: activeset.ActiveSetProjector(c.v, I4, np.ones(4), margin=-1.0),
        InputError,
        "margin",
    ),
    row(
        "ActiveSetProjector-n_seed",
        lambda c: activeset.ActiveSetProjector(c.v, I4, np.ones(4), n_seed=0),
        InputError,
        "n_seed",
    ),
    row(
        "ActiveSetProjector-polish",
        lambda c: activeset.ActiveSetProjector(c.v, I4, np.ones(4), polish=1),
        InputError,
        "polish",
    ),
]

# --- satcert -------------------------------------------------------------------------------
ROWS += rows_for(
    "saturation_model-u_max",
    BAD_POSITIVE,
    lambda c, v: satcert.saturation_model(c.ref, v),
    InputError,
    "u_max",
)
ROWS += [
    row(
        "saturation_model-below-peak",
        lambda c: satcert.saturation_model(c.ref, 1e-3),
        InputError,
        "u_max",
    ),
    row(
        "saturation_model-model",
        lambda c: satcert.saturation_model(c.ref, 1e3, model="x"),
        InputError,
        "model",
    ),
    row(
        "saturation_model-every",
        lambda c: satcert.saturation_model(c.ref, 1e3, every=0),
        InputError,
        "every",
    ),
    row("saturation_model-ref", lambda c: satcert.saturation_model("ref", 1e3), InputError, "ref"),
    row("initial_error_map-ref", lambda c: satcert.initial_error_map(c.p), InputError, "ref"),
    row("torque_sensitivity-ref", lambda c: satcert.torque_sensitivity(None), InputError, "ref"),
    row(
        "neglected_torque-P",
        lambda c: satcert.neglected_torque(NOT_PD, np.ones((2, 4))),
        InputError,
        "P",
    ),
    row(
        "neglected_torque-c",
        lambda c: satcert.neglected_torque(I4, np.ones((2, 3))),
        InputError,
        "c",
    ),
    row("box_radius-P", lambda c: satcert.box_radius(np.full((4, 4), NAN), c.J), InputError, "P"),
    row("delta_section-J", lambda c: satcert.delta_section(I4, np.ones((4, 3))), InputError, "J"),
    row(
        "check-K", lambda c: satcert.check(c.K[:3], I4, c.v, c.J, c.sat, 0.1, 0.1), InputError, "K"
    ),
    row(
        "check-P",
        lambda c: satcert.check(c.K, np.full((4, 4), NAN), c.v, c.J, c.sat, 0.1, 0.1),
        InputError,
        "P",
    ),
    row(
        "check-sat", lambda c: satcert.check(c.K, I4, c.v, c.J, "sat", 0.1, 0.1), InputError, "sat"
    ),
    row(
        "check-rate",
        lambda c: satcert.check(c.K, I4, c.v, c.J, c.sat, -0.1, 0.1),
        InputError,
        "rate",
    ),
    row(
        "check-radius",
        lambda c: satcert.check(c.K, I4, c.v, c.J, c.sat, 0.1, "r"),
        InputError,
        "radius",
    ),
    row(
        "certify_linear-sat", lambda c: satcert.certify_linear(c.K, c.v, c.J, {}), InputError, "sat"
    ),
    row(
        "certify_sector-K",
        lambda c: satcert.certify_sector(np.ones(5), c.v, c.J, c.sat),
        InputError,
        "K",
    ),
    row("design-J", lambda c: satcert.design(c.v, np.ones((4, 2)), c.sat), InputError, "J"),
    row(
        "sample_ellipse-P",
        lambda c: satcert.sample_ellipse(-np.eye(2), 4, 0),
        InputError,
        "P_delta",
    ),
    row("sample_ellipse-n", lambda c: satcert.sample_ellipse(np.eye(2), 0, 0), InputError, "n"),
    row(
        "sample_ellipse-seed",
        lambda c: satcert.sample_ellipse(np.eye(2), 4, "s"),
        InputError,
        "seed",
    ),
    row(
        "sample_ellipse-boundary",
        lambda c: satcert.sample_ellipse(np.eye(2), 4, 0, 2.0),
        InputError,
        "boundary_fraction",
    ),
    row("plant_check-cert", lambda c: satcert.plant_check(c.p, c.ref, "cert"), InputError, "cert"),
    row("plant_check-plant", lambda c: satcert.plant_check("p", c.ref, None), InputError, "plant"),
    row(
        "region_constraints-sat",
        lambda c: satcert.region_constraints(c.v, c.J, "sat", 0.1),
        InputError,
        "sat",
    ),
    row("impact_jacobian-g", lambda c: certify.impact_jacobian(c.ref), InputError, "Gait"),
    row("step_transitions-g", lambda c: certify.step_transitions(c.ref, c.Kw), InputError, "Gait"),
    row("step_transitions-K", lambda c: certify.step_transitions(c.g, [1.0]), InputError, "K"),
    row("impact_growth-P", lambda c: satcert.impact_growth(NOT_PD, I4), InputError, "P"),
    row("impact_growth-Xi", lambda c: satcert.impact_growth(I4, np.eye(3)), InputError, "Xi"),
    row("walking_model-g", lambda c: certify.walking_model(c.ref, 10.0), InputError, "Gait"),
    row("walking_model-u_max", lambda c: certify.walking_model(c.g, -1.0), InputError, "u_max"),
    row("max_common_rate-K", lambda c: certify.max_common_rate(c.K[:3], c.v), InputError, "K"),
    row(
        "max_common_rate-iters",
        lambda c: certify.max_common_rate(c.K, c.v, iters=0),
        InputError,
        "iters",
    ),
    row(
        "min_impact_growth-Xi",
        lambda c: certify.min_impact_growth(c.K, c.v, np.eye(3), 0.1),
        InputError,
        "Xi",
    ),
    row(
        "min_impact_growth-rate",
        lambda c: certify.min_impact_growth(c.K, c.v, I4, -1.0),
        InputError,
        "rate",
    ),
    row(
        "certify_across_impact-kind",
        lambda c: certify.certify_across_impact(c.K, c.v, None, kind="x"),
        InputError,
        "kind",
    ),
    row(
        "step_rows-wm",
        lambda c: certify.step_rows(c.K, np.zeros((3, 4, 4)), "wm"),
        InputError,
        "WalkingModel",
    ),
    row(
        "check_step_map-lam",
        lambda c: certify.check_step_map(I4, I4, np.ones((2, 4)), c.J, 1.5, 0.1),
        InputError,
        "lam",
    ),
    row(
        "check_step_map-M",
        lambda c: certify.check_step_map(I4, np.eye(3), np.ones((2, 4)), c.J, 0.5, 0.1),
        InputError,
        "M",
    ),
    row(
        "certify_step_map-g",
        lambda c: certify.certify_step_map(c.ref, c.Kw, None),
        InputError,
        "Gait",
    ),
    row(
        "certify_step_map-wm",
        lambda c: certify.certify_step_map(c.g, c.Kw, "wm"),
        InputError,
        "WalkingModel",
    ),
    row(
        "walk_check-radius",
        lambda c: certify.walk_check(c.g, c.Kw, I4, -0.1, 10.0),
        InputError,
        "radius",
    ),
    row(
        "walk_check-u_max",
        lambda c: certify.walk_check(c.g, c.Kw, I4, 0.1, NAN),
        InputError,
        "u_max",
    ),
    row(
        "walk_check-n", lambda c: certify.walk_check(c.g, c.Kw, I4, 0.1, 10.0, n=2), InputError, "n"
    ),
    row(
        "walk_check-g", lambda c: certify.walk_check(c.ref, c.Kw, I4, 0.1, 10.0), InputError, "Gait"
    ),
    row(
        "walk_check-P", lambda c: certify.walk_check(c.g, c.Kw, NOT_PD, 0.1, 10.0), InputError, "P"
    ),
    row(
        "certify_scheduled-wm",
        lambda c: certify.certify_scheduled(c.g, c.Kw, "wm"),
        InputError,
        "WalkingModel",
    ),
]

# --- refine --------------------------------------------------------------------------------
ROWS += [
    row("smooth_max-temp", lambda c: refine.smooth_max(jnp.ones(3), 0.0), InputError, "temp"),
    row("loss-cfg", lambda c: refine.loss(c.K, c.p, c.ref, c.x0s, "cfg"), InputError, "cfg"),
    row(
        "loss-K",
        lambda c: refine.loss(c.K[:2], c.p, c.ref, c.x0s, refine.LossConfig(n_steps=16)),
        InputError,
        "K",
    ),
    row(
        "loss-x0s",
        lambda c: refine.loss(c.K, c.p, c.ref, c.x0, refine.LossConfig(n_steps=16)),
        InputError,
        "x0s",
    ),
    row(
        "walk_loss-cfg",
        lambda c: walking.walk_loss(c.Kw, c.w, c.g, c.gx0s, refine.LossConfig()),
        InputError,
        "cfg",
    ),
    row(
        "walk_loss-record_nodes",
        lambda c: walking.walk_loss(
            c.Kw, c.w, c.g, c.gx0s, walking.WalkLossConfig(walk=walking.WalkConfig())
        ),
        InputError,
        "record_nodes",
    ),
    row(
        "walk_loss-plant",
        lambda c: walking.walk_loss(c.Kw, c.p, c.g, c.gx0s, walking.WalkLossConfig()),
        InputError,
        "Walker",
    ),
    row("make_optimizer-lr", lambda c: refine.make_optimizer(lr=0.0), InputError, "lr"),
    row("make_optimizer-clip", lambda c: refine.make_optimizer(clip="1"), InputError, "clip"),
    row(
        "refine-projector",
        lambda c: refine.refine((NOT_PD, np.ones(4)), c.x0s, None, objective=c.objective),
        InputError,
        "projector",
    ),
    row(
        "refine-Q0",
        lambda c: refine.refine((NOT_PD, np.ones(4)), c.x0s, c.projector, objective=c.objective),
        InputError,
        "Q0",
    ),
    row(
        "refine-start",
        lambda c: refine.refine("start", c.x0s, c.projector, objective=c.objective),
        InputError,
        "start",
    ),
    row(
        "refine-cfg",
        lambda c: refine.refine((I4, np.ones(4)), c.x0s, None, objective=c.objective, cfg="c"),
        InputError,
        "cfg",
    ),
    row(
        "refine-cfg-steps",
        lambda c: refine.refine(
            (I4, np.ones(4)), c.x0s, None, objective=c.objective, cfg=refine.RefineConfig(steps=-1)
        ),
        InputError,
        "steps",
    ),
    row(
        "refine-objective",
        lambda c: refine.refine((I4, np.ones(4)), c.x0s, None, objective=3),
        InputError,
        "objective",
    ),
    row(
        "refine-objective-cfg",
        lambda c: refine.Objective.one_step(c.p, c.ref, cfg=walking.WalkLossConfig()),
        InputError,
        "cfg",
    ),
    row(
        "refine-log",
        lambda c: refine.refine((I4, np.ones(4)), c.x0s, c.projector, objective=c.objective, log=3),
        InputError,
        "log",
    ),
    row("sample_deltas-n", lambda c: refine.sample_deltas(0, 1), InputError, "n"),
    row(
        "sample_deltas-bound", lambda c: refine.sample_deltas(4, 1, bound=-0.1), InputError, "bound"
    ),
    row(
        "SectorRegion-region",
        lambda c: refine.SectorRegion(c.v, c.J, c.sat, -1.0, 0.1, np.ones(4), 1.0),
        InputError,
        "region",
    ),
    row(
        "SectorRegion-sat",
        lambda c: refine.SectorRegion(c.v, c.J, "sat", 0.1, 0.1, np.ones(4), 1.0),
        InputError,
        "sat",
    ),
    row(
        "SectorRegion.of-cert",
        lambda c: refine.SectorRegion.of("cert", c.v, c.J, c.sat, 0.1),
        InputError,
        "cert",
    ),
]

# --- distributed and gradient --------------------------------------------------------------
ROWS += [
    row("launch_local-n", lambda c: distributed.launch_local(0, "m", []), InputError, "n"),
    row("launch_local-module", lambda c: distributed.launch_local(2, 5, []), InputError, "module"),
    row(
        "launch_local-argv", lambda c: distributed.launch_local(2, "m", "argv"), InputError, "argv"
    ),
    row(
        "launch_local-timeout",
        lambda c: distributed.launch_local(2, "m", [], timeout=-1.0),
        InputError,
        "timeout",
    ),
    row("launch_or_join-n", lambda c: distributed.launch_or_join(0, "m", []), InputError, "n"),
    row("shard_rows-n", lambda c: distributed.shard_rows(0), InputError, "n"),
    row("shard_rows-str", lambda c: distributed.shard_rows("4"), InputError, "n"),
    row("gather_rows-n", lambda c: distributed.gather_rows(np.zeros(2), -1), InputError, "n"),
    row("map_sharded-fn", lambda c: distributed.map_sharded("fn", 4), InputError, "fn"),
    row("from_main-fn", lambda c: distributed.from_main(None, None), InputError, "fn"),
    row(
        "distributed.evaluate-sample",
        lambda c: distributed.evaluate(c.p, c.ref, c.K, "s"),
        InputError,
        "sample",
    ),
    row(
        "initialize-coordinator",
        lambda c: distributed.initialize("nohost", 1, 0),
        InputError,
        "coordinator",
    ),
    row(
        "initialize-process_id",
        lambda c: distributed.initialize("h:1", 2, -1),
        InputError,
        "process_id",
    ),
    row(
        "value_and_grad-mode",
        lambda c: gradient.value_and_grad(sum, mode="sideways"),
        InputError,
        "mode",
    ),
    row("value_and_grad-f", lambda c: gradient.value_and_grad("f"), InputError, "f"),
    row(
        "grad-has_aux", lambda c: gradient.value_and_grad(sum, has_aux="no"), InputError, "has_aux"
    ),
]


@pytest.mark.parametrize("call, exc, word", ROWS)
def test_hostile_call_is_refused_by_name(c, call, exc, word):
    """Each bad call raises the jaxacro error of its class, and the message names the problem."""
    with pytest.raises(JaxacroError) as info:
        call(c)
    assert isinstance(info.value, exc), f"{type(info.value).__name__}: {info.value}"
    assert word.lower() in str(info.value).lower(), str(info.value)


def test_the_table_is_large_and_covers_every_module():
    """≥ 150 rows, every module of the public API represented."""
    ids = [p.id for p in ROWS]
    assert len(ids) == len(set(ids)) and len(ids) >= 150
    for fn in (
        "walk",
        "walk_batch",
        "solve_gait",
        "rollout",
        "return_map",
        "impact",
        "draw",
        "saturation_model",
        "h2",
        "box",
        "refine",
        "launch_local",
        "Walker",
        "Params",
        "RolloutConfig",
        "WalkConfig",
        "Projector",
        "ActiveSetProjector",
    ):
        assert any(i.startswith(fn + "-") for i in ids), fn


# ---------------------------------------------------------------------------------------------
# Valid inputs: numpy and JAX scalars, 0-d arrays, lists, float32


SCALARS = {
    "int": 3,
    "np.int64": np.int64(3),
    "np.float32": np.float32(3.0),
    "jax-0d": jnp.asarray(3.0),
    "np-0d": np.asarray(3.0),
}


@pytest.mark.parametrize("kind", SCALARS)
def test_number_accepts_every_real_scalar(kind):
    v = validate.number("x", SCALARS[kind], positive=True)
    assert type(v) is float and v == 3.0


@pytest.mark.parametrize("kind", ["int", "np.int64"])
def test_count_accepts_integers_and_rolloutconfig_numpy_int(kind):
    assert validate.count("n", SCALARS[kind]) == 3
    cfg = rollout.RolloutConfig(n_steps=np.int64(64))
    assert cfg.n_steps == 64 and type(cfg.n_steps) is int
    assert hash(cfg) == hash(rollout.RolloutConfig(n_steps=64))  # static, one compile


def test_float32_is_converted_to_float64():
    a = validate.vector("K", np.ones(4, np.float32), 4)
    assert a.dtype == np.float64
    b = validate.vector("K", jnp.ones(4, jnp.float32), 4)
    assert b.dtype == jnp.float64 and isinstance(b, jax.Array)
    w = DEFAULT_WALKER.replace(m=np.float32(1.5), l=jnp.asarray(0.25))
    assert type(w.m) is float and w.m == 1.5 and type(w.l) is float
    p = DEFAULT_PARAMS.replace(m1=np.float32(4.5))
    assert type(p.m1) is float
    assert Walker.from_dict(w.to_dict()) == w


def test_valid_inputs_of_every_kind_give_the_same_result(c):
    """K and x0 as lists, float32, JAX arrays: the same rollout and walk as float64 numpy."""
    base = rollout.rollout(c.p, c.ref, c.K, c.x0, cfg=c.cfg, save="summary")
    for K, x0 in ((list(c.K), list(c.x0)), (jnp.asarray(c.K), jnp.asarray(c.x0))):
        got = rollout.rollout(c.p, c.ref, K, x0, cfg=c.cfg, save="summary")
        np.testing.assert_array_equal(np.asarray(got.x_final), np.asarray(base.x_final))
    # float32 is converted: the same as its float64 value; a float32 u_max as a float
    K32 = c.K.astype(np.float32)
    want = rollout.rollout(
        c.p, c.ref, K32.astype(np.float64), c.x0, cfg=c.cfg, save="summary", u_max=1e3
    )
    got = rollout.rollout(c.p, c.ref, K32, c.x0, cfg=c.cfg, save="summary", u_max=np.float32(1e3))
    np.testing.assert_array_equal(np.asarray(got.x_final), np.asarray(want.x_final))
    r1 = walking.walk(c.g, c.Kw, c.gx0, None, c.wcfg)
    r2 = walking.walk(c.g, [0, 0, 0, 0], list(c.gx0), None, c.wcfg)
    np.testing.assert_array_equal(np.asarray(r1.x_plus), np.asarray(r2.x_plus))
    r3 = walking.walk(c.g, c.Kw, c.gx0, jnp.asarray(1e3), c.wcfg)
    assert np.all(np.isfinite(np.asarray(r3.x_plus)))


# ---------------------------------------------------------------------------------------------
# Under transformation: the layer passes traced values through


def test_public_entries_under_jit_vmap_and_grad(c):
    """Each checked entry point runs with traced arguments (jit, vmap, grad) and agrees with the
    eager call."""

    # rollout: grad with respect to K and u_max
    def f(K, u):
        return rollout.rollout(c.p, c.ref, K, c.x0, cfg=c.cfg, u_max=u, save="summary").peak_tau

    g_K, g_u = jax.grad(f, argnums=(0, 1))(jnp.asarray(c.K), 1e3)
    assert np.all(np.isfinite(np.asarray(g_K))) and np.isfinite(float(g_u))
    # walk under vmap (traced x0), walk_batch under jit
    wk = lambda K, x: walking.walk(c.g, K, x, None, c.wcfg).x_plus  # noqa: E731
    want = np.asarray(wk(c.Kw, c.gx0))
    vm = jax.vmap(wk, in_axes=(None, 0))(c.Kw, jnp.asarray(c.gx0s))
    np.testing.assert_allclose(np.asarray(vm[0]), want, rtol=1e-12)
    wb = jax.jit(lambda x: walking.walk_batch(c.g, c.Kw, x, 50.0, c.wcfg).steps_survived)
    assert wb(c.gx0s).shape == (2,)
    # the model layer, impact, gait interpolation, coordinates under vmap
    xs = jnp.asarray(c.gx0s)
    dx = jax.vmap(lambda x: model.dynamics(c.w, x, 0.0))(xs)
    np.testing.assert_allclose(np.asarray(dx[0]), np.asarray(model.dynamics(c.w, c.gx0, 0.0)))
    xp = jax.vmap(lambda x: impact.impact(c.w, x)[0])(xs)
    assert xp.shape == (2, 4)
    ts = jnp.linspace(0.0, float(c.g.T), 3)
    np.testing.assert_allclose(
        np.asarray(jax.vmap(lambda t: gait.gait_state(c.g, t))(ts)[0]),
        np.asarray(c.g.x0),
        atol=1e-12,
    )
    xr = jax.jit(lambda t: reference.reference_state(c.ref, t))(0.0)
    np.testing.assert_allclose(np.asarray(xr), np.asarray(c.ref.x[0]), atol=1e-12)
    # a Walker / Params built inside jit from traced leaves, and grad through them
    th = jax.grad(lambda m: model.theta(DEFAULT_WALKER.replace(m=m)).theta1)(1.0)
    a, b, l_ = DEFAULT_WALKER.l - DEFAULT_WALKER.b, DEFAULT_WALKER.b, DEFAULT_WALKER.l
    np.testing.assert_allclose(float(th), a**2 + l_**2, rtol=1e-12)  # ∂θ1/∂m = a² + l²
    assert b > 0
    # the return map under jit and its Jacobian through jacfwd
    xn, tc = jax.jit(lambda x: poincare.return_map(c.g, c.Kw, x))(c.gx0)
    assert np.all(np.isfinite(np.asarray(xn))) and np.isfinite(float(tc))
    # the walking loss under the forward-mode gradient of refine
    vg = gradient.value_and_grad(
        lambda K: walking.walk_loss(
            K,
            c.w,
            c.g,
            c.gx0s,
            walking.WalkLossConfig(
                walk=walking.WalkConfig(n_per_step=32, max_steps=1, record_nodes=True)
            ),
        )[0],
        "forward",
    )
    val, grad_ = vg(jnp.asarray(c.Kw))
    assert np.isfinite(float(val)) and grad_.shape == (4,)


# ---------------------------------------------------------------------------------------------
# No silent NaN, and the errors contract


def test_poincare_refuses_a_map_that_is_not_defined(c):
    """A gain that throws the walker off its gait has no return map near x_ref(0): poincare says
    so (SolverError) instead of returning a NaN spectral radius."""
    with pytest.raises(SolverError, match="not finite"):
        poincare.poincare(c.g, np.array([1e6, 1e6, 1e6, 1e6]))


def test_walk_from_finite_inputs_returns_finite_results_or_a_flag(c):
    """A violent gain: the result is finite, and the failure is a flag with the step."""
    r = walking.walk(c.g, np.array([1e4, 1e4, 1e4, 1e4]), c.gx0, 5.0, c.wcfg)
    for field in ("x_plus", "t_touchdown", "peak_tau", "scuff", "impulse"):
        assert np.all(np.isfinite(np.asarray(getattr(r, field)))), field
    flags = np.asarray(r.flags)
    assert int(r.steps_survived) == 1 or np.any(flags == 0)


_BARE = {"ValueError", "RuntimeError", "TypeError"}


def test_no_bare_builtin_raise_in_the_package():
    """Every error jaxacro raises on purpose is a JaxacroError: no ``raise ValueError`` etc."""
    root = Path(__file__).resolve().parents[2] / "jaxacro"
    bad = []
    for path in sorted(root.rglob("*.py")):  # the subpackages too (jaxacro/walking)
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Raise) and node.exc is not None:
                exc = node.exc.func if isinstance(node.exc, ast.Call) else node.exc
                if isinstance(exc, ast.Name) and exc.id in _BARE:
                    bad.append(f"{path.relative_to(root)}:{node.lineno} raise {exc.id}")
    assert not bad, bad

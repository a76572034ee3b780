"""The Acrobot model (docs/method.md §1) against independent references: Lagrangian, energy,
scipy."""

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from jaxacro.model import DEFAULT_PARAMS, Params, dynamics, energy, mass_matrix, theta

P = DEFAULT_PARAMS


def _random_states(n, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.uniform([-1.0, 1.5], [1.0, 4.8], size=(n, 2))
    dq = rng.uniform(-8, 8, size=(n, 2))
    return np.concatenate([q, dq], axis=1)


@functools.partial(jax.jit, static_argnums=(0, 3))
def _rk4(f, x0, h, n):
    """x(n h) by n fixed steps of classical RK4 for dx/dt = f(x)."""

    def step(x, _):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), None

    return jax.lax.scan(step, x0, None, length=n)[0]


def test_dynamics_match_euler_lagrange_by_autodiff():
    """d/dt ∂L/∂dq − ∂L/∂q = (0, τ) with L = ½ dqᵀ D dq − V, solved for ddq by autodiff."""
    th = theta(P)

    def lagrangian(q, dq):
        v = th.g * (th.theta4 * jnp.cos(q[0]) + th.theta5 * jnp.cos(q[0] + q[1]))
        return 0.5 * dq @ mass_matrix(P, q) @ dq - v

    def ddq_lagrange(x, tau):
        q, dq = x[:2], x[2:]
        m = jax.hessian(lagrangian, argnums=1)(q, dq)
        cross = jax.jacfwd(jax.grad(lagrangian, argnums=1), argnums=0)(q, dq) @ dq
        dl_dq = jax.grad(lagrangian, argnums=0)(q, dq)
        return jnp.linalg.solve(m, jnp.array([0.0, tau]) + dl_dq - cross)

    rng = np.random.default_rng(1)
    for x in _random_states(20):
        tau = rng.uniform(-10, 10)
        np.testing.assert_allclose(
            dynamics(P, x, tau)[2:], ddq_lagrange(x, tau), rtol=1e-11, atol=1e-10
        )


def test_energy_conserved_rk4_long_rollout():
    """Unforced motion over 5 s of fixed-step RK4 (h = 1e-4 s): relative energy drift < 1e-9."""
    f = jax.jit(lambda x: dynamics(P, x, 0.0))
    x0 = jnp.array([-0.3, np.pi + 0.4, 2.0, -3.0])
    xT = _rk4(f, x0, 1e-4, 50_000)
    e0, eT = float(energy(P, x0)), float(energy(P, xT))
    assert abs(eT - e0) / abs(e0) < 1e-9


def test_unforced_motion_matches_solve_ivp_and_conserves_energy():
    f = jax.jit(lambda x: dynamics(P, x, 0.0))
    x0 = np.array([0.2, np.pi - 0.5, -1.0, 4.0])
    sol = solve_ivp(
        lambda t, x: np.asarray(f(x)),
        (0, 2.0),
        x0,
        method="DOP853",
        rtol=1e-10,
        atol=1e-12,
        dense_output=True,
    )
    assert sol.success
    e = np.array([float(energy(P, x)) for x in sol.y.T])
    assert np.max(np.abs(e - e[0])) / abs(e[0]) < 1e-8

    # Independent integrator: fixed-step RK4 agrees with the adaptive solution at t = 2 s.
    xT = _rk4(f, jnp.asarray(x0), 2e-4, 10_000)
    np.testing.assert_allclose(xT, sol.y[:, -1], rtol=0, atol=1e-7)


def test_mass_matrix_positive_definite():
    for x in _random_states(50):
        assert np.all(np.linalg.eigvalsh(np.asarray(mass_matrix(P, x[:2]))) > 0)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"m1": -1.0}, "m1 must be positive"),
        ({"l2": 0.0}, "l2 must be positive"),
        ({"I1": float("nan")}, "I1 must be finite"),
        ({"I1": 0.0}, "I1 must be positive"),
        # θ2 = m2 l2² + I2 ≤ θ3 = m2 l1 l2 when l1 ≫ l2 and I2 small
        ({"l1": 5.0, "I2": 1e-4}, "θ2 > θ3"),
    ],
)
def test_bad_parameters_raise_clear_error(change, message):
    with pytest.raises(ValueError, match=message):
        P.replace(**change)


def test_theta1_condition_is_checked():
    # θ1 = (m1+m2) l1² + I1 must exceed θ3 = m2 l1 l2: fails for a long, heavy swing leg.
    with pytest.raises(ValueError, match="θ1 > θ3"):
        Params(m1=0.01, m2=10.0, l1=0.1, l2=5.0, I1=1e-4, I2=1.0)


@pytest.mark.parametrize("rel", [-1e-3, 1e-3])
def test_lemma_conditions_at_their_boundary(rel):
    """θ2 = m2 l2² + I2 and θ1 = (m1+m2) l1² + I1 set to θ3 = m2 l1 l2 times (1 + rel): rejected
    just below, accepted just above."""
    # θ3 = 0.5, θ2 = 0.25 + I2 (θ1 = 2.1 ≫ θ3)
    p2 = dict(m1=1.0, m2=1.0, l1=1.0, l2=0.5, I1=0.1, I2=0.5 * (1 + rel) - 0.25)
    # θ3 = 1.0, θ1 = 0.275 + I1 (θ2 = 4.1 ≫ θ3)
    p1 = dict(m1=0.1, m2=1.0, l1=0.5, l2=2.0, I1=1.0 * (1 + rel) - 0.275, I2=0.1)
    for d, message in ((p2, "θ2 > θ3"), (p1, "θ1 > θ3")):
        if rel < 0:
            with pytest.raises(ValueError, match=message):
                Params(**d)
        else:
            th = theta(Params(**d))
            assert th.theta1 > th.theta3 and th.theta2 > th.theta3


def test_params_json_roundtrip_and_errors(tmp_path):
    path = tmp_path / "p.json"
    path.write_text(json.dumps(P.to_dict()))
    assert Params.from_json(path) == P
    path.write_text(json.dumps({**P.to_dict(), "m3": 1.0}))
    with pytest.raises(ValueError, match="unknown parameter"):
        Params.from_json(path)
    path.write_text(json.dumps({"m1": 1.0}))
    with pytest.raises(ValueError, match="missing parameter"):
        Params.from_json(path)
    path.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        Params.from_json(path)
    with pytest.raises(ValueError, match="not found"):
        Params.from_json(tmp_path / "absent.json")


def test_params_are_a_vmappable_pytree():
    batch = jax.tree.map(lambda v: jnp.array([v, 1.05 * v]), P)
    x = jnp.array([0.1, np.pi, 1.0, -1.0])
    out = jax.vmap(lambda p: dynamics(p, x, 0.5))(batch)
    np.testing.assert_allclose(out[0], dynamics(P, x, 0.5), rtol=1e-14)
    assert not np.allclose(out[1], out[0])

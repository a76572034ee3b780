"""The walker with identical legs: θ against the bodies' energies, the dynamics against a
hand-derived Euler–Lagrange model, validation, and the model layer taking a walker."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxacro import coords, model
from jaxacro.errors import InputError
from jaxacro.walking.walker import DEFAULT_WALKER, Walker, positions
from tests.support import walker_physics as wp

WALKERS = [
    DEFAULT_WALKER,
    Walker(m=0.8, l=0.3, b=0.1, I_c=0.02, m_H=1.5, g=9.81),  # θ2 > θ3
    Walker(m=1.0, l=0.25, b=0.2, I_c=0.0, m_H=2.0),  # point-mass legs
]


def _states(n=5, seed=0):
    rng = np.random.default_rng(seed)
    q = np.stack([rng.uniform(-0.6, 0.6, n), np.pi + rng.uniform(-1.0, 1.0, n)], axis=1)
    return np.concatenate([q, rng.normal(0, 2, (n, 2))], axis=1)


def _body_energies(w, x):
    """Kinetic energy from the bodies' positions differentiated by autodiff; potential from
    their heights."""
    q, dq = jnp.asarray(x[:2]), jnp.asarray(x[2:])

    def pos(z):
        p = positions(w, z)
        return jnp.stack([p["stance_com"], p["hip"], p["swing_com"]])

    r, v = jax.jvp(pos, (q,), (dq,))
    masses = jnp.array([w.m, w.m_H, w.m])
    om = jnp.stack([dq[0], dq[0] + dq[1]])
    ke = 0.5 * jnp.sum(masses * jnp.sum(v * v, axis=1)) + 0.5 * w.I_c * jnp.sum(om**2)
    return float(ke), float(w.g * jnp.sum(masses * r[:, 1]))


@pytest.mark.parametrize("w", WALKERS)
def test_theta_matches_energies_of_the_bodies(w):
    th = model.theta(w)
    for x in _states():
        ke, pe = _body_energies(w, x)
        ke_model = 0.5 * x[2:] @ np.asarray(model.mass_matrix(w, jnp.asarray(x[:2]))) @ x[2:]
        pe_model = w.g * (th.theta4 * np.cos(x[0]) + th.theta5 * np.cos(x[0] + x[1]))
        np.testing.assert_allclose(ke_model, ke, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(pe_model, pe, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(float(model.energy(w, jnp.asarray(x))), ke + pe, rtol=1e-12)


@pytest.mark.parametrize("w", WALKERS)
def test_dynamics_match_hand_derived_euler_lagrange(w):
    for x, tau in zip(_states(seed=1), (0.0, 1.3, -2.0, 0.4, 5.0), strict=True):
        got = np.asarray(model.dynamics(w, jnp.asarray(x), tau))
        np.testing.assert_allclose(got[:2], x[2:], rtol=0, atol=0)
        np.testing.assert_allclose(got[2:], wp.ddq(w, x, tau), rtol=1e-11, atol=1e-11)


def test_alpha_beta_of_walker_match_independent_form():
    w = DEFAULT_WALKER
    for x in _states(seed=2):
        al, be = coords.alpha_beta(w, jnp.asarray(x))
        # the torque for w = 0 and w = 1 from the hand-derived dynamics gives α and β
        t0, t1 = wp.tau_for_w(w, x, 0.0), wp.tau_for_w(w, x, 1.0)
        np.testing.assert_allclose(1.0 / float(al), t1 - t0, rtol=1e-10)
        np.testing.assert_allclose(-float(be) / float(al), t0, rtol=1e-10, atol=1e-10)


def test_theta_accepts_params_theta_and_walker():
    th = model.theta(model.DEFAULT_PARAMS)
    assert model.theta(th) is th
    np.testing.assert_allclose(th.theta1, (4.777967 + 1.759031) * 0.250999**2 + 0.340403)
    tw = model.theta(DEFAULT_WALKER)
    # θ of docs/walking.md §1 at the default walker, by hand
    m, l, b, mh = 1.0, 0.25, 0.125, 3.0
    ic, a = m * l**2 / 12, l - b
    want = (ic + m * a**2 + (mh + m) * l**2, ic + m * b**2, m * l * b, m * a + (mh + m) * l, m * b)
    np.testing.assert_allclose(tw[:5], want, rtol=1e-15)


def test_walker_is_a_pytree_and_jits():
    f = jax.jit(lambda w, x: model.dynamics(w, x, 0.1))
    x = jnp.asarray(_states(1)[0])
    np.testing.assert_allclose(f(DEFAULT_WALKER, x), model.dynamics(DEFAULT_WALKER, x, 0.1))


@pytest.mark.parametrize(
    "kw, msg",
    [
        (dict(m=-1.0), "m must be positive"),
        (dict(b=0.3), "must not exceed"),
        (dict(I_c=-0.1), "I_c must be non-negative"),
        (dict(l=float("nan")), "finite"),
        (dict(b=0.25, I_c=0.0, m_H=0.0), "singular"),
    ],
)
def test_walker_validation(kw, msg):
    d = {**DEFAULT_WALKER.to_dict(), **kw}
    with pytest.raises(InputError, match=msg):
        Walker(**d)


def test_walker_from_dict_errors():
    with pytest.raises(InputError, match="unknown"):
        Walker.from_dict({**DEFAULT_WALKER.to_dict(), "foo": 1})
    with pytest.raises(InputError, match="missing"):
        Walker.from_dict({"m": 1.0})
    with pytest.raises(InputError, match="must be a number"):
        Walker.from_dict({**DEFAULT_WALKER.to_dict(), "m": "heavy"})
    assert Walker.from_dict(DEFAULT_WALKER.to_dict()) == DEFAULT_WALKER

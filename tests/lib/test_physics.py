"""The Acrobot from first principles: energies built from the bodies' positions, masses and
inertias, then θ, D, C, G, the dynamics and the linearising coordinates checked against the
Euler–Lagrange equations by automatic differentiation — never against the code's own formulas.

Body model (paper (1)–(7), jaxacro.model docstring): stance foot at the origin, q1 from the
upward vertical; link 1 is a body of mass m1 centred at the hip, a distance l1 from the foot,
with inertia I1 about its centre; link 2 is a body of mass m2 centred a distance l2 from the
hip along the swing leg (absolute angle q1 + q2), with inertia I2 about its centre:

    hip = l1 (sin q1, cos q1),   c2 = hip + l2 (sin(q1+q2), cos(q1+q2)).

The parameter sets are random (not the defaults), so a wrong coefficient cannot hide behind
reference numbers of one configuration.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxacro import coords
from jaxacro import model as M

RTOL = 1e-12  # float64 rounding of O(1) expressions; a 1% error in a θ is 1e10 times larger


def _random_params(n, seed):
    """n valid parameter sets (θ1 > θ3, θ2 > θ3), far from the defaults."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        d = dict(
            m1=rng.uniform(0.5, 8.0),
            m2=rng.uniform(0.3, 4.0),
            l1=rng.uniform(0.1, 1.2),
            l2=rng.uniform(0.1, 1.2),
            I1=rng.uniform(0.005, 0.8),
            I2=rng.uniform(0.005, 0.8),
            g=rng.uniform(1.0, 20.0),
        )
        try:
            out.append(M.Params(**d))
        except ValueError:  # violates Lemma 2.1's θ1 > θ3, θ2 > θ3: draw again
            continue
    return out


PARAMS = _random_params(6, seed=11)


def _states(n, seed):
    rng = np.random.default_rng(seed)
    q = rng.uniform([-1.3, 0.2], [1.3, 2 * np.pi - 0.2], size=(n, 2))
    dq = rng.uniform(-6, 6, size=(n, 2))
    return np.concatenate([q, dq], axis=1)


XS = _states(8, seed=12)


def _positions(p, q):
    """Hip (the centre of link 1) and the centre of link 2, shape (2, 2)."""
    hip = p.l1 * jnp.stack([jnp.sin(q[0]), jnp.cos(q[0])])
    c2 = hip + p.l2 * jnp.stack([jnp.sin(q[0] + q[1]), jnp.cos(q[0] + q[1])])
    return jnp.stack([hip, c2])


def kinetic(p, q, dq):
    """T = ½ m1 |v_hip|² + ½ I1 ω1² + ½ m2 |v_c2|² + ½ I2 ω2², velocities by jvp of positions."""
    v = jax.jvp(lambda q: _positions(p, q), (q,), (dq,))[1]
    w1, w2 = dq[0], dq[0] + dq[1]
    return 0.5 * (p.m1 * v[0] @ v[0] + p.I1 * w1**2 + p.m2 * v[1] @ v[1] + p.I2 * w2**2)


def potential(p, q):
    """V = g (m1 y_hip + m2 y_c2)."""
    pos = _positions(p, q)
    return p.g * (p.m1 * pos[0, 1] + p.m2 * pos[1, 1])


def lagrangian(p, q, dq):
    return kinetic(p, q, dq) - potential(p, q)


@jax.jit
def el_terms(p, q, dq):
    """Euler–Lagrange pieces: D = ∂²L/∂dq², the velocity terms C(q,dq)dq =
    (∂²L/∂dq∂q) dq − ∂T/∂q, and G = ∂V/∂q; then D ddq + C dq + G = (0, τ2)."""
    D = jax.hessian(lagrangian, argnums=2)(p, q, dq)
    cross = jax.jacfwd(jax.grad(lagrangian, argnums=2), argnums=1)(p, q, dq) @ dq
    Cdq = cross - jax.grad(kinetic, argnums=1)(p, q, dq)
    G = jax.grad(potential, argnums=1)(p, q)
    return D, Cdq, G


@jax.jit
def el_ddq(p, x, tau):
    D, Cdq, G = el_terms(p, x[:2], x[2:])
    return jnp.linalg.solve(D, jnp.array([0.0, tau]) - Cdq - G)


@jax.jit
def _theta_pieces(p):
    z = jnp.zeros(2)
    Dh = jax.hessian(kinetic, argnums=2)(p, jnp.array([0.3, np.pi / 2]), z)
    D0 = jax.hessian(kinetic, argnums=2)(p, jnp.array([0.3, 0.0]), z)
    v_half = potential(p, jnp.array([0.0, np.pi / 2]))
    v_zero = potential(p, jnp.array([0.0, 0.0]))
    return jnp.stack(
        [Dh[0, 0] - Dh[1, 1], Dh[1, 1], D0[0, 1] - Dh[0, 1], v_half / p.g, (v_zero - v_half) / p.g]
    )


def theta_from_lagrangian(p):
    """θ1..θ5 read off the Lagrangian: D(q2 = π/2) = [[θ1+θ2, θ2], [θ2, θ2]],
    D12(0) − D12(π/2) = θ3, V(0, π/2) = gθ4, V(0, 0) − V(0, π/2) = gθ5."""
    return np.asarray(_theta_pieces(p))


@pytest.mark.parametrize("i", range(len(PARAMS)))
def test_theta_from_the_bodies(i):
    p = PARAMS[i]
    th = M.theta(p)
    got = np.array([th.theta1, th.theta2, th.theta3, th.theta4, th.theta5])
    np.testing.assert_allclose(got, theta_from_lagrangian(p), rtol=RTOL, atol=0)
    assert th.g == p.g


@jax.jit
def _mechanics(p, xs):
    """Code and first-principles values of D, C dq, G, dD/dt − 2C, ddq and energy at states xs."""

    def one(x):
        q, dq = x[:2], x[2:]
        D, Cdq, G = el_terms(p, q, dq)
        C = M.coriolis(p, q, dq)
        Ddot = jax.jvp(lambda q: M.mass_matrix(p, q), (q,), (dq,))[1]
        tau = 0.7 * jnp.sin(3 * x[0]) + 2.0
        return dict(
            D=(M.mass_matrix(p, q), D),
            Cdq=(C @ dq, Cdq),
            G=(M.gravity(p, q), G),
            skew=(Ddot - 2 * C, -(Ddot - 2 * C).T),
            ddq=(M.dynamics(p, x, tau)[2:], el_ddq(p, x, tau)),
            qdot=(M.dynamics(p, x, tau)[:2], dq),
            energy=(M.energy(p, x), kinetic(p, q, dq) + potential(p, q)),
        )

    return jax.vmap(one)(xs)


@jax.jit
def _coordinates(p, xs):
    """ξ = T(x), ∇p, d11, α, β from the code, and from the Lagrangian: σ = ∂T/∂dq1 (the momentum
    conjugate to q1, the angular momentum about the foot), ξ3 = dσ/dt = ∂L/∂q1 = −∂V/∂q1 (T does
    not depend on q1), ξ4 = dξ3/dt, ∇p = (1, D12/D11) (dξ1/dt = σ/d11, paper (12)), and α, β
    from dξ4/dt = α τ2 + β along the Euler–Lagrange flow (two torques)."""

    def xi3(q):
        return -jax.grad(potential, argnums=1)(p, q)[0]

    def xi4(x):
        return jax.jvp(xi3, (x[:2],), (x[2:],))[1]

    def one(x):
        q, dq = x[:2], x[2:]
        D = jax.hessian(kinetic, argnums=2)(p, q, dq)
        sigma = jax.grad(kinetic, argnums=2)(p, q, dq)[0]
        d0 = jax.jvp(xi4, (x,), (jnp.concatenate([dq, el_ddq(p, x, 0.0)]),))[1]
        d1 = jax.jvp(xi4, (x,), (jnp.concatenate([dq, el_ddq(p, x, 1.0)]),))[1]
        a, b = coords.alpha_beta(p, x)
        return dict(
            xi234=(coords.to_xi(p, x)[1:], jnp.stack([sigma, xi3(q), xi4(x)])),
            grad_p=(
                jax.grad(lambda q: coords.p_of_q(p, q))(q),
                jnp.stack([1.0, D[0, 1] / D[0, 0]]),
            ),
            d11=(coords.d11(p, q[1]), D[0, 0]),
            alpha=(a, d1 - d0),
            beta=(b, d0),
        )

    return jax.vmap(one)(xs)


def _check(pairs, rtol):
    """Each (code, reference) pair agrees to rtol relative to the reference's magnitude."""
    for name, (got, want) in pairs.items():
        got, want = np.asarray(got), np.asarray(want)
        scale = max(float(np.max(np.abs(want))), 1e-300)
        np.testing.assert_allclose(got, want, rtol=rtol, atol=rtol * scale, err_msg=name)


@pytest.mark.parametrize("i", range(len(PARAMS)))
def test_mass_coriolis_gravity_dynamics_energy_from_euler_lagrange(i):
    """D, C dq, G, ddq and the energy equal the Euler–Lagrange terms of L = T − V built from the
    bodies; C is the Christoffel form (dD/dt − 2C skew-symmetric: passivity)."""
    _check(_mechanics(PARAMS[i], jnp.asarray(XS)), rtol=1e-11)


@pytest.mark.parametrize("i", range(len(PARAMS)))
def test_linearising_coordinates_from_the_lagrangian(i):
    _check(_coordinates(PARAMS[i], jnp.asarray(XS)), rtol=1e-10)


def test_default_parameters_too():
    """The same first-principles checks at the default parameters (the paper's configuration)."""
    p = M.DEFAULT_PARAMS
    th = M.theta(p)
    got = np.array([th.theta1, th.theta2, th.theta3, th.theta4, th.theta5])
    np.testing.assert_allclose(got, theta_from_lagrangian(p), rtol=RTOL, atol=0)
    _check(_mechanics(p, jnp.asarray(XS)), rtol=1e-11)
    _check(_coordinates(p, jnp.asarray(XS)), rtol=1e-10)

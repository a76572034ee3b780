"""The fast walking kernel (``jaxacro.walking.kernel``) against an independent hybrid integrator
(scipy solve_ivp, DOP853 at rtol 1e-12, event location on the SPEC §11 guard, hand-derived
dynamics, the conservation-law impact map: tests/support/hybrid_reference.py) over 10 steps,
unsaturated and at ±10 Nm;
against ``walking.walk`` at fine RK4; ``walk`` against ``walk_batch``; the failure flags; the
reverse-mode gradient, with a trajectory in the batch that blows up inside a grid step, against
forward mode and central differences (docs/performance.md §5)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxacro import lmi, polytopes
from jaxacro import walking as Wk
from jaxacro.errors import InputError
from jaxacro.walking import kernel as H
from tests.support.hybrid_reference import guard_clearance, guard_margins, scipy_walk

N_STEPS = 10
CFG = H.HybridConfig(max_steps=N_STEPS)
# nominal and perturbed post-impact velocities (δ up to ±20%), one batch shape for every call
DELTAS = ((0.0, 0.0), (-0.2, -0.2), (-0.2, 0.2), (0.05, 0.2))


@pytest.fixture(scope="module")
def setup(gait_256, gait_mu):
    g, mu = gait_256, gait_mu  # solve_gait(n_steps=256), its 100 μ samples (tests/conftest.py)
    K = np.asarray(lmi.h2(polytopes.box(mu).vertices).require().K)
    return g, K


def _starts(g, deltas):
    x0 = np.asarray(g.x0)
    d = np.asarray(deltas, dtype=float)
    return np.concatenate([np.broadcast_to(x0[:2], d.shape), x0[2:] * (1 + d)], axis=1)


@pytest.mark.parametrize("u_max, saturates", [(None, False), (10.0, False), (4.0, True)])
def test_walk_matches_scipy_with_events_over_ten_steps(setup, u_max, saturates):
    """Unsaturated, at the paper's ±10 Nm (which these starts do not reach with this gain) and at
    ±4 Nm (reached: the located saturation switches are exercised)."""
    g, K = setup
    x0s = _starts(g, DELTAS)
    r = H.walk_batch(g, K, jnp.asarray(x0s), u_max, CFG)
    assert np.all(np.asarray(r.steps_survived) == N_STEPS)
    for i, x0 in enumerate(x0s):
        want_x, want_t = scipy_walk(g, K, x0, u_max, N_STEPS)
        np.testing.assert_allclose(np.asarray(r.t_touchdown[i]), want_t, rtol=0, atol=1e-7)
        np.testing.assert_allclose(np.asarray(r.x_plus[i]), want_x, rtol=0, atol=1e-6)
    if saturates:  # the limit was reached: the saturated method was exercised
        assert float(np.max(np.asarray(r.peak_tau))) == pytest.approx(u_max)


def test_walk_agrees_with_fine_rk4_walk(setup):
    """Where the guards agree (touchdown well past step_min), today's RK4 walk at T/1024 and the
    DOP853 kernel give the same steps (the RK4 walk tracks the gait's Hermite grid, the kernel
    the gait's ODE: they differ at the 1e-8 level, amplified over the steps)."""
    g, K = setup
    x0s = jnp.asarray(_starts(g, DELTAS))
    r = H.walk_batch(g, K, x0s, None, CFG)
    cfg = Wk.WalkConfig(n_per_step=1024, max_steps=N_STEPS)
    ref = Wk.walk_batch(g, K, x0s, None, cfg)
    np.testing.assert_array_equal(np.asarray(r.steps_survived), np.asarray(ref.steps_survived))
    np.testing.assert_allclose(np.asarray(r.t_touchdown), np.asarray(ref.t_touchdown), atol=1e-6)
    np.testing.assert_allclose(np.asarray(r.x_plus), np.asarray(ref.x_plus), atol=1e-5)
    np.testing.assert_allclose(np.asarray(r.impulse), np.asarray(ref.impulse), atol=1e-4)


def test_walk_is_walk_batch_of_one(setup):
    g, K = setup
    x0s = jnp.asarray(_starts(g, DELTAS))
    rb = H.walk_batch(g, K, x0s, None, CFG)
    r1 = H.walk(g, K, x0s[1], None, CFG)
    for a, b in zip(jax.tree_util.tree_leaves(r1), jax.tree_util.tree_leaves(rb)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b[1]), rtol=1e-12, atol=1e-12)


def test_failures_are_flagged_and_finite(setup):
    g, K = setup
    x0s = jnp.asarray(_starts(g, ((0.0, 0.0), (0.4, 0.4), (-0.6, -0.6), (2.0, 2.0))))
    r = H.walk_batch(g, K, x0s, None, CFG)
    for leaf in jax.tree_util.tree_leaves(r):
        assert np.all(np.isfinite(np.asarray(leaf, dtype=float)))
    assert int(r.steps_survived[0]) == N_STEPS
    failed = np.stack([np.asarray(f) for f in r.flags], axis=1)  # (B, 5)
    assert np.all(failed[0] == -1)
    for b in range(1, 4):
        s = int(r.steps_survived[b])
        assert s < N_STEPS  # these starts do not walk
        assert np.min(failed[b][failed[b] >= 0]) == s  # flagged at the step it happened
        assert not np.any(np.asarray(r.completed[b, s:]))


# walking starts (the last lands at step_min 1.2 mm below the ground: a guard dip inside a grid
# step) and one that blows up inside its first grid steps (non-finite: the lane the masking
# before the step did not cover). (2.0, 2.0) was the blowing-up start before the dip fix: scipy
# lands it before it blows up, and at K + 1e-4 |K_1| the kernel does too (the loss jumps).
GRAD_DELTAS = ((-0.1, -0.1), (-0.15, 0.1), (6.0, 6.0), (0.4, 0.4))
GRAD_CFG = H.HybridConfig(max_steps=2, record_nodes=True)
FD_REL = 1e-4  # the central differences' step, relative to |K_i|
GRAZE_FACTOR = 10  # a start's guard margin must exceed this many times its change over the step


def _fd_gains(K):
    """The gains the central differences evaluate: K ± FD_REL |K_i| e_i."""
    K = np.asarray(K)
    return [K + s * FD_REL * abs(K[i]) * np.eye(4)[i] for i in range(4) for s in (1, -1)]


def _assert_no_grazing_landing(g, K, x0s, walks):
    """No start of the gradient test grazes a landing within the central differences' step (the
    walk is not differentiable there: the loss jumps or kinks). On the scipy reference, at K and
    at each K ± FD_REL |K_i| e_i: the walking starts' guard margins (``guard_margins``: near
    misses, landings near the corner of the guard, shallow dips; per step), the failing start's
    clearance before it blows up (``guard_clearance``). Each must exceed GRAZE_FACTOR times its
    largest change over those gains: then it stays positive over the whole step."""
    for x0, walking in zip(np.asarray(x0s), walks):
        if walking:
            m = [guard_margins(g, k, x0, None, GRAD_CFG.max_steps) for k in [K, *_fd_gains(K)]]
        else:
            m = [np.atleast_1d(guard_clearance(g, k, x0, None)) for k in [K, *_fd_gains(K)]]
        m = np.array(m)
        change = np.max(np.abs(m[1:] - m[0]), axis=0)
        assert np.all(m[0] > GRAZE_FACTOR * change), (x0, m[0], change)
        assert np.all(m > 0), (x0, m)


def _grad_loss(g, u_max):
    def loss(K, x0s):
        r = H.walk_batch(g, K, x0s, u_max, GRAD_CFG)
        on = r.nodes.active & r.completed[..., None]
        e = jnp.sum((r.x_plus[:, -1] - g.x0[None]) ** 2, axis=-1)
        peak = jnp.sum(jnp.where(on, r.nodes.tau**2, 0.0)) / jnp.maximum(jnp.sum(on), 1)
        walked = jnp.mean(jnp.where(r.completed[:, -1], e, 1.0))
        return walked + 1e-3 * peak + jnp.mean(r.t_touchdown), (r.steps_survived, r.flags)

    return loss


def test_reverse_gradient_with_failing_lanes_matches_forward_mode_and_differences(setup):
    """Reverse mode through the kernel is finite with failing trajectories in the batch (one
    non-finite inside its first grid steps) and equals forward mode (``jax.jvp`` along each of
    K's basis directions: the columns of ``jacfwd``, one compiled program) and central
    differences. A trajectory's gradient w.r.t. its own start is defined through the steps it
    completed: zero for the lane that fails in its first step (its terms are constants). The
    starts are first checked to be away from grazing landings over the differences' step."""
    g, K = setup
    _assert_no_grazing_landing(g, K, _starts(g, GRAD_DELTAS), [True, True, False, True])
    x0s = jnp.asarray(_starts(g, GRAD_DELTAS))
    K = jnp.asarray(K)
    loss = _grad_loss(g, None)
    (gK, gx), (survived, flags) = jax.jit(jax.grad(loss, argnums=(0, 1), has_aux=True))(K, x0s)
    gK, gx, survived = np.asarray(gK), np.asarray(gx), np.asarray(survived)
    assert list(survived) == [2, 2, 0, 2]
    assert int(flags.nonfinite[2]) == 0  # blew up inside its first step
    assert np.all(np.isfinite(gK)) and np.all(np.isfinite(gx))
    np.testing.assert_array_equal(gx[2], 0.0)
    assert np.all(gx[[0, 1, 3]] != 0.0)

    @jax.jit
    def value_and_jvp(K, v):
        return jax.jvp(lambda k: loss(k, x0s)[0], (K,), (v,))

    for i in range(4):
        fwd = float(value_and_jvp(K, jnp.zeros(4).at[i].set(1.0))[1])
        assert gK[i] == pytest.approx(fwd, rel=1e-9)
        dk = FD_REL * abs(float(K[i]))
        e = jnp.zeros(4).at[i].set(dk)
        cd = (float(value_and_jvp(K + e, e)[0]) - float(value_and_jvp(K - e, e)[0])) / (2 * dk)
        assert gK[i] == pytest.approx(cd, rel=1e-5)


def test_config_is_checked():
    with pytest.raises(InputError, match="multiple of chunk"):
        H.HybridConfig(n_steps=30, chunk=4)
    with pytest.raises(InputError, match="t_max"):
        H.HybridConfig(t_max=1.0)

"""Closed-loop rollout (SPEC §7): kernel vs the core functions, accuracy vs scipy's solve_ivp,
zero error stays on the reference, saturation bound, flags, no recompilation, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from table1_gains import GAINS

from jaxacro import coords
from jaxacro import reference as R
from jaxacro import rollout as RO
from jaxacro.model import DEFAULT_PARAMS, dynamics


@pytest.fixture(scope="module")
def ref():
    return R.pseudo_passive_step()


def _reference_rhs(ref, K, u_max):
    """The closed loop written with the core functions only (independent of the fused kernel)."""
    p = ref.params
    K = jnp.asarray(K)

    @jax.jit
    def rhs(t, x):
        e = coords.to_xi(p, x) - R.reference_xi(ref, t)
        a, b = coords.alpha_beta(p, x)
        tau = (K @ e - b) / a
        if u_max is not None:
            tau = jnp.clip(tau, -u_max, u_max)
        return dynamics(p, x, tau)

    return lambda t, x: np.asarray(rhs(t, x))


def _solve_ivp(ref, K, x0, u_max):
    sol = solve_ivp(
        _reference_rhs(ref, K, u_max),
        (0.0, ref.T),
        np.asarray(x0),
        method="DOP853",
        rtol=1e-10,
        atol=1e-12,
    )
    assert sol.success
    return sol.y[:, -1]


def test_kernel_matches_core_functions(ref):
    p = DEFAULT_PARAMS
    rng = np.random.default_rng(0)
    K = jnp.asarray(GAINS["prism"])
    for _ in range(20):
        x = ref.x[rng.integers(0, ref.x.shape[0])] + jnp.asarray(rng.normal(0, [0.1, 0.1, 1, 1]))
        xr = R.reference_xi(ref, float(rng.uniform(0, ref.T)))
        a, b = coords.alpha_beta(p, x)
        tau = (K @ (coords.to_xi(p, x) - xr) - b) / a
        np.testing.assert_allclose(RO.control(p, x, xr, K), tau, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(
            RO.control(p, x, xr, K, u_max=3.0), jnp.clip(tau, -3, 3), rtol=1e-12, atol=1e-9
        )
        np.testing.assert_allclose(
            RO.closed_loop_field(p, x, xr, K), dynamics(p, x, tau), rtol=1e-11, atol=1e-8
        )
        # model mismatch: controller on nominal, plant heavier
        plant = p.replace(m2=1.05 * p.m2, I1=0.97 * p.I1)
        np.testing.assert_allclose(
            RO.closed_loop_field(plant, x, xr, K, ctrl=p),
            dynamics(plant, x, tau),
            rtol=1e-11,
            atol=1e-8,
        )


def _final_error(ref, design, u_max, locate=True, n=RO.DEFAULT_N_STEPS):
    K = GAINS[design]
    x0 = RO.initial_state(ref, (0.2, 0.2))
    tr = RO.rollout(DEFAULT_PARAMS, ref, K, x0, n_steps=n, u_max=u_max, locate_switches=locate)
    assert not bool(tr.flags.failed)
    return np.max(np.abs(np.asarray(tr.x[-1]) - _solve_ivp(ref, K, x0, u_max)))


@pytest.mark.parametrize("design", ["box", "h2-sampling"])
@pytest.mark.parametrize("u_max", [None, 10.0])
def test_accuracy_against_solve_ivp(ref, design, u_max):
    """Fixed-step RK4 (default step) vs DOP853 (rtol 1e-10) on the same closed loop, δ = 0.2.

    Measured: < 1e-9 unsaturated, < 7e-7 saturated with located switches (every design).
    """
    err = _final_error(ref, design, u_max)
    assert err < (1e-8 if u_max is None else 1e-6), err


def test_accuracy_without_switch_location(ref):
    """Plain RK4 through the clip's kinks: low order, still < 1e-4 at the default step."""
    assert _final_error(ref, "box", 10.0, locate=False) < 1e-4


@pytest.mark.slow
@pytest.mark.parametrize("design", list(GAINS))
@pytest.mark.parametrize("u_max", [None, 10.0, 25.0])
def test_accuracy_against_solve_ivp_all_designs(ref, design, u_max):
    err = _final_error(ref, design, u_max)
    assert err < (1e-8 if u_max is None else 1e-6), err


@pytest.mark.parametrize("u_max", [None, 10.0])
def test_zero_error_stays_on_reference(ref, u_max):
    x0s = jnp.broadcast_to(ref.x[0], (len(GAINS), 4))
    for K in GAINS.values():
        tr = RO.rollout_batch(DEFAULT_PARAMS, ref, K, x0s[:1], u_max=u_max)
        x_ref = jax.vmap(lambda t: R.reference_state(ref, t))(tr.t[0])
        assert not bool(tr.flags.failed[0])
        assert float(jnp.max(jnp.abs(tr.x[0] - x_ref))) < 1e-8
        assert float(jnp.max(jnp.abs(tr.e[0]))) < 1e-8
        np.testing.assert_allclose(tr.tau[0], ref.tau[:: 4096 // RO.DEFAULT_N_STEPS], atol=1e-6)


def test_saturation_is_respected(ref):
    d = np.random.default_rng(1).uniform(-0.2, 0.2, (16, 2))
    for u_max in (2.0, 10.0):
        tr = RO.rollout_batch(
            DEFAULT_PARAMS, ref, GAINS["box"], RO.initial_state(ref, d), n_steps=512, u_max=u_max
        )
        assert float(jnp.max(jnp.abs(tr.tau))) <= u_max
        assert float(jnp.max(jnp.abs(tr.tau))) == pytest.approx(u_max)  # it does saturate


def test_failures_are_flagged_not_nan(ref):
    """A slow stance leg (δ1 = −0.2) drives the loop to s(q) = 0; a state tipping over falls."""
    x0 = jnp.stack(
        [
            RO.initial_state(ref, (-0.2, 0.15)),
            jnp.array([-1.4, np.pi + 0.5, -8.0, 0.0]),
            RO.initial_state(ref, (0.0, 0.0)),
        ]
    )
    for u_max in (None, 10.0):
        tr = RO.rollout_batch(
            DEFAULT_PARAMS, ref, GAINS["h2-sampling"], x0, n_steps=512, u_max=u_max
        )
        assert bool(jnp.all(jnp.isfinite(tr.x))) and bool(jnp.all(jnp.isfinite(tr.tau)))
        assert bool(tr.flags.singular[0]) and bool(tr.flags.failed[0])
        assert bool(tr.flags.fell[1])
        assert not bool(tr.flags.failed[2])
        # sticky freeze: the state stops at the last good one
        assert float(jnp.max(jnp.abs(tr.x[0, -1] - tr.x[0, -2]))) == 0.0
    s = RO.rollout_summary_batch(
        DEFAULT_PARAMS, ref, GAINS["h2-sampling"], x0, n_steps=512, u_max=10.0
    )
    np.testing.assert_array_equal(s.flags.failed, tr.flags.failed)
    assert float(s.min_abs_s[0]) < RO.DEFAULT_S_MIN


def test_no_recompilation(ref):
    """Changing K, x0, u_max (value), the plant values or the reference never recompiles."""
    p = DEFAULT_PARAMS
    x0 = RO.initial_state(ref, (0.1, 0.1))
    RO.rollout(p, ref, GAINS["box"], x0, n_steps=64, u_max=10.0)
    RO.rollout_summary_batch(p, ref, GAINS["box"], jnp.stack([x0, x0]), n_steps=64)
    n1, n2 = RO._trajectory_jit._cache_size(), RO._summary_batch_jit._cache_size()
    ref2 = ref._replace(x=ref.x * 1.0, sigma0=ref.sigma0 + 1e-9)
    for K, x, u in ((GAINS["prism"], x0 * 1.01, 5.0), (np.array(GAINS["h2-box"]), x0, 20)):
        RO.rollout(p.replace(m1=p.m1 * 1.01), ref2, K, x, n_steps=64, u_max=u)
        RO.rollout_summary_batch(p, ref2, K, jnp.stack([x, x]) * 0.99, n_steps=64)
    assert RO._trajectory_jit._cache_size() == n1
    assert RO._summary_batch_jit._cache_size() == n2


def test_batch_matches_single_and_mismatch(ref):
    p = DEFAULT_PARAMS
    d = np.array([[0.2, 0.2], [0.1, -0.1], [0.05, 0.15]])
    x0s = RO.initial_state(ref, d)
    K = GAINS["h2-prism"]
    batch = RO.rollout_batch(p, ref, K, x0s, n_steps=256, u_max=10.0)
    summ = RO.rollout_summary_batch(p, ref, K, x0s, n_steps=256, u_max=10.0)
    one = RO.rollout(p, ref, K, x0s[1], n_steps=256, u_max=10.0)
    np.testing.assert_allclose(batch.x[1], one.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(summ.x_final, batch.x[:, -1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(summ.peak_tau, jnp.max(jnp.abs(batch.tau), axis=1), atol=1e-12)
    np.testing.assert_allclose(summ.e_final, batch.e[:, -1], atol=1e-12)
    np.testing.assert_allclose(summ.e0, batch.e[:, 0], atol=1e-12)
    # ctrl = plant through the mismatch path equals the shared path
    mm = RO.rollout_batch(p, ref, K, x0s, ctrl=p, n_steps=256, u_max=10.0)
    np.testing.assert_allclose(mm.x, batch.x, rtol=0, atol=1e-10)
    # a batch of plants (model-mismatch sweep) against one plant at a time
    m1 = jnp.array([0.97, 1.0, 1.03]) * p.m1
    plants = jax.tree_util.tree_map(lambda v: jnp.full(3, v), p).replace(m1=m1)
    sweep = RO.rollout_summary_batch(
        plants, ref, K, x0s, ctrl=p, n_steps=256, u_max=10.0, batch_plant=True
    )
    for i in range(3):
        one = RO.rollout_batch(
            p.replace(m1=float(m1[i])), ref, K, x0s, ctrl=p, n_steps=256, u_max=10.0
        )
        np.testing.assert_allclose(sweep.x_final[i], one.x[i, -1], rtol=0, atol=1e-12)
    assert float(jnp.max(jnp.abs(sweep.x_final[0] - sweep.x_final[1]))) > 1e-3


def test_gradients_match_finite_differences(ref):
    p = DEFAULT_PARAMS
    x0 = RO.initial_state(ref, (0.2, 0.2))
    K0 = jnp.asarray(GAINS["h2-sampling"])

    def loss(k_rel, x):
        tr = RO.rollout(p, ref, K0 * (1 + k_rel), x, n_steps=256, u_max=30.0)
        return jnp.sum(tr.e[-1] ** 2) + 1e-3 * jnp.sum(tr.tau**2) / tr.tau.shape[0]

    gk, gx = jax.grad(loss, argnums=(0, 1))(jnp.zeros(4), x0)
    assert bool(jnp.all(jnp.isfinite(gk))) and bool(jnp.all(jnp.isfinite(gx)))
    eps = 1e-6
    for j in range(4):
        dk = jnp.zeros(4).at[j].set(eps)
        fd = (loss(dk, x0) - loss(-dk, x0)) / (2 * eps)
        np.testing.assert_allclose(gk[j], fd, rtol=1e-4, atol=1e-8)
        dx = jnp.zeros(4).at[j].set(eps)
        fd = (loss(jnp.zeros(4), x0 + dx) - loss(jnp.zeros(4), x0 - dx)) / (2 * eps)
        np.testing.assert_allclose(gx[j], fd, rtol=1e-4, atol=1e-6)


def test_initial_state_and_validation(ref):
    x0 = RO.initial_state(ref, (0.2, -0.1))
    np.testing.assert_allclose(x0[:2], ref.x[0, :2])
    np.testing.assert_allclose(x0[2:], ref.x[0, 2:] * jnp.array([1.2, 0.9]))
    assert RO.initial_state(ref, np.zeros((5, 2))).shape == (5, 4)
    with pytest.raises(ValueError, match="u_max"):
        RO.rollout(DEFAULT_PARAMS, ref, GAINS["box"], x0, u_max=-1.0)
    with pytest.raises(ValueError, match="n_steps"):
        RO.rollout(DEFAULT_PARAMS, ref, GAINS["box"], x0, n_steps=0)

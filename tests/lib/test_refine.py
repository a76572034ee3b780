"""Tests of the certified gain refinement (docs/method.md §9): map back, gradients, compilation,
loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxacro import coords, lmi, polytopes, rollout
from jaxacro import reference as R
from jaxacro import refine as RF

N_STEPS = 256  # short rollouts keep the tests fast (the loss is the same function)
# How far below the stated decay margin γ a projected iterate's certificate margin may fall: the
# SDP's accuracy (CLARABEL, tolerances 1e-9 in the scaled problem). Measured deficits: up to
# 3.6e-6 at γ = 2e-3 (a refine iterate), 3e-8 at γ = 1e-2; a projection enforcing 55% of γ
# misses by 9e-4 and 4.5e-3 (18 and 90 times the slack).
MARGIN_SLACK = 5e-5


@pytest.fixture(scope="module")
def setup(ref_1024):
    ref = ref_1024  # R.pseudo_passive_step(n_steps=1024) (tests/conftest.py)
    _, mus = R.mu_samples(ref, 60)
    hull = polytopes.hull(mus)
    res = lmi.h2(hull.vertices).require()
    cset = lmi.Projector(hull.vertices, res.Q, res.Y, margin=2e-3, samples=mus)
    return ref, mus, hull, res, cset


def test_projection_of_feasible_point_is_itself(setup):
    _, _, _, res, cset = setup
    assert cset.lmi_slack(res.K, res.Q) > 0
    p = cset.project(res.K, res.Q)  # the exact shortcut: no SDP
    assert not p.sdp and np.array_equal(p.K, res.K)
    p = cset.project(res.K, res.Q, force_sdp=True)  # the SDP itself
    assert p.sdp and p.status.ok
    np.testing.assert_allclose(p.K, res.K, rtol=1e-5)
    assert p.distance < 1e-5


def test_projection_of_infeasible_point_is_certified(setup):
    _, mus, hull, res, cset = setup
    K_t = 0.4 * res.K  # far too small a gain: not quadratically stabilising on the hull
    assert cset.lmi_slack(K_t, res.Q) < 0
    assert lmi.lyapunov_for_gain(K_t, hull.vertices) is None
    p = cset.project(K_t, res.Q)
    assert p.sdp and p.distance > 0
    cert = lmi.certify(p.K, hull.vertices, mus, Q=p.Q)
    assert cert.certified
    # γ bounds the margin from below up to the solver's accuracy ("optimal_inaccurate" is
    # accepted; the certificate, not the solver, decides); the target is infeasible, so its
    # projection lies on the boundary: the margin is γ (measured: γ − 6e-7 for γ = 2e-3)
    assert cset.margin - MARGIN_SLACK <= cert.margin <= cset.margin + MARGIN_SLACK
    # projecting the projection again changes nothing
    p2 = cset.project(p.K, p.Q, force_sdp=True)
    np.testing.assert_allclose(p2.K, p.K, rtol=1e-4)


@pytest.mark.parametrize("gamma", [2e-3, 1e-2])
def test_projection_meets_the_stated_margin(setup, gamma):
    """For each stated γ, infeasible targets (too small, and a mis-scaled gain) are mapped onto
    the boundary of the set: the independent certificate's margin is γ to the SDP's accuracy."""
    _, mus, hull, res, _ = setup
    proj = lmi.Projector(hull.vertices, res.Q, res.Y, margin=gamma, samples=mus)
    for K_t in (0.4 * res.K, res.K * np.array([1.0, 0.3, 1.0, 1.0])):
        assert proj.lmi_slack(K_t, res.Q) < 0
        p = proj.project(K_t, res.Q)
        assert p.sdp
        cert = lmi.certify(p.K, hull.vertices, mus, Q=p.Q)
        assert cert.certified
        assert gamma - MARGIN_SLACK <= cert.margin <= gamma + MARGIN_SLACK, (gamma, cert.margin)
        # and the set's own LMI slack agrees (≥ 0 up to the same accuracy)
        assert proj.lmi_slack(p.K, p.Q) >= -MARGIN_SLACK


def test_projection_sdp_is_built_once_and_resolved(setup):
    """The SDP is compiled by cvxpy once (DPP): later targets only change a Parameter."""
    _, _, _, res, cset = setup
    prob = cset._prob
    cset.project(0.5 * res.K, res.Q, force_sdp=True)
    compiled = prob._cache.param_prog
    assert compiled is not None
    cset.project(0.45 * res.K, res.Q, force_sdp=True)
    assert cset._prob is prob and prob._cache.param_prog is compiled


def _batch_trajectory(ref, K, x0s, n_steps):
    """Call site of the rollout used by the loss: node states (B, N+1, 4), torques (B, N+1),
    failure flags (B,)."""
    cfg = rollout.RolloutConfig(n_steps=n_steps)
    tr = rollout.rollout_batch(ref.params, ref, K, x0s, cfg=cfg)
    return np.asarray(tr.x), np.asarray(tr.tau), np.asarray(tr.flags.failed)


def _loss_by_hand(ref, x, tau, failed, cfg):
    """The loss of refine's docstring, term by term, in numpy from the trajectories."""
    B, n1, _ = x.shape
    alive = np.ones((B, n1))
    for b in range(B):  # a failed trajectory is frozen: alive up to its last moving node
        frozen = np.flatnonzero(np.all(x[b, 1:] == x[b, :-1], axis=1))
        if frozen.size:
            alive[b, frozen[0] + 1 :] = 0.0
    a = cfg.tau_cap * np.tanh(np.sqrt(tau**2 + cfg.eps**2) / cfg.tau_cap)
    z = a[alive > 0] / cfg.temp
    peak = cfg.temp * (z.max() + np.log(np.sum(np.exp(z - z.max()))))  # log-sum-exp
    x_ref = np.asarray(ref.x)
    e0 = np.sum((x[:, 0] - x_ref[0]) ** 2, axis=1)
    eT = np.sum((x[:, -1] - x_ref[-1]) ** 2, axis=1)
    rho = np.where(failed, cfg.fail_penalty, eT / e0)
    s = np.abs(np.asarray(jax.vmap(jax.vmap(lambda x: coords.singularity(ref.params, x[:2])))(x)))
    min_s = np.where(alive > 0, s, np.inf).min(axis=1)
    barrier = np.mean(np.logaddexp(0.0, (cfg.s_warn - min_s) / cfg.s_width))  # softplus
    terms = dict(
        peak=peak / cfg.tau_scale, track=cfg.w_track * rho.mean(), sing=cfg.w_sing * barrier
    )
    return terms, dict(peak_smooth=peak, track=rho.mean(), min_s=min_s.min(), failed=failed.mean())


def test_loss_equals_its_terms_computed_by_hand(setup):
    """Every term of the loss counts (weights chosen so that each is a sizeable part of it) and
    equals an independent numpy evaluation from the rollout's trajectories."""
    ref, _, _, res, _ = setup
    # one case fails (δ1 = −0.2 drives the loop to s = 0: the fail_penalty branch and the mask)
    x0s = rollout.initial_state(ref, np.array([[0.2, 0.2], [-0.2, 0.15], [0.1, -0.1]]))
    cfg = RF.LossConfig(n_steps=N_STEPS, temp=2.0, w_track=0.3, w_sing=2.0, s_warn=4.0, s_width=0.5)
    x, tau, failed = _batch_trajectory(ref, res.K, x0s, N_STEPS)
    assert failed.tolist() == [False, True, False]
    terms, aux_want = _loss_by_hand(ref, x, tau, failed, cfg)
    value, aux = RF.loss(jnp.asarray(res.K), ref.params, ref, x0s, cfg)
    total = sum(terms.values())
    for name, v in terms.items():  # each term is more than 1% of the loss
        assert v > 0.01 * total, (name, v, total)
    np.testing.assert_allclose(float(value), total, rtol=1e-10, atol=0)
    for name, v in aux_want.items():
        np.testing.assert_allclose(float(getattr(aux, name)), v, rtol=1e-10, atol=0, err_msg=name)


def test_loss_gradient_matches_central_differences(setup):
    ref, _, _, res, _ = setup
    x0s = rollout.initial_state(ref, np.array([[0.05, -0.05], [0.1, 0.1], [-0.05, 0.08]]))
    cfg = RF.LossConfig(n_steps=N_STEPS, temp=2.0)
    plant = ref.params

    def f(K):
        return RF.loss(K, plant, ref, x0s, cfg)[0]

    K0 = jnp.asarray(res.K)
    g = np.asarray(jax.jit(jax.grad(f))(K0))
    fj = jax.jit(f)
    fd = np.zeros(4)
    for j in range(4):
        h = 1e-5 * abs(float(K0[j]))
        e = jnp.zeros(4).at[j].set(h)
        fd[j] = (float(fj(K0 + e)) - float(fj(K0 - e))) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-9 * np.max(np.abs(fd)))


def test_step_does_not_recompile(setup):
    ref, _, _, res, _ = setup
    x0s = rollout.initial_state(ref, RF.sample_deltas(2, 0))
    opt = RF.make_optimizer(0.02)
    step = RF.make_step(opt, RF.LossConfig(n_steps=N_STEPS))
    th = jnp.zeros(4)
    state = opt.init(th)
    K0 = jnp.asarray(res.K)
    th1, state1, *_ = step(th, state, K0, ref.params, ref, x0s)
    step(th1, state1, K0 * 1.01, ref.params, ref, x0s)
    assert step._cache_size() == 1


def _refine(setup, n_train: int, seed: int, steps: int):
    """``RF.refine`` from the setup's start (Q, Y) over n_train drawn δ's, lr 0.05, quiet."""
    ref, _, _, res, cset = setup
    x0s = rollout.initial_state(ref, RF.sample_deltas(n_train, seed))
    cfg = RF.RefineConfig(steps=steps, lr=0.05, print_every=0)
    loss = RF.LossConfig(n_steps=N_STEPS)
    objective = RF.Objective.one_step(ref.params, ref, loss)
    return RF.refine(res, x0s, cset, objective=objective, cfg=cfg)


def test_every_iterate_is_certified(setup):
    _, mus, hull, _, cset = setup
    out = _refine(setup, 4, 3, steps=4)
    assert len(out.history) == 5
    assert any(h.sdp for h in out.history[:-1])  # the map back was exercised
    for h in out.history:
        assert h.margin >= cset.margin - MARGIN_SLACK
        # the independent (numpy) certificate, re-run on every iterate's (K, Q)
        cert = lmi.certify(np.asarray(h.K), hull.vertices, mus, Q=h.Q)
        assert cert.certified and cert.margin >= cset.margin - MARGIN_SLACK
    assert out.certificate.certified
    assert out.history[out.best_it].loss == min(h.loss for h in out.history)


def test_rejected_projection_keeps_the_last_certified_iterate(setup, monkeypatch):
    """If the certificate rejects a mapped point, the loop keeps the previous (certified)
    iterate and records the step as rejected: here every mapped point is rejected."""
    cset = setup[4]
    real = cset.certify
    calls = []

    def reject_after_start(K, Q):
        calls.append(1)
        c = real(K, Q)
        return c if len(calls) == 1 else c._replace(certified=False)

    monkeypatch.setattr(cset, "certify", reject_after_start)
    out = _refine(setup, 2, 5, steps=2)
    assert len(calls) == 3  # the start and two mapped points
    assert [h.accepted for h in out.history[:-1]] == [False, False]
    for h in out.history:
        np.testing.assert_array_equal(np.asarray(h.K), out.K0)
    np.testing.assert_array_equal(out.K, out.K0)


def test_smooth_max_bounds():
    x = jnp.array([[1.0, 3.0], [2.5, -1.0]])
    m = float(RF.smooth_max(x, 0.1))
    assert 3.0 <= m <= 3.0 + 0.1 * np.log(4) + 1e-12
    # masked entries do not count
    w = jnp.array([[1.0, 0.0], [1.0, 1.0]])
    assert 2.5 <= float(RF.smooth_max(x, 0.1, where=w)) <= 2.5 + 0.1 * np.log(3) + 1e-12


def test_alive_mask_detects_freeze():
    x = jnp.stack([jnp.arange(5.0)] * 4, axis=-1)
    x = x.at[3:].set(x[2])  # frozen from node 2 on
    np.testing.assert_array_equal(np.asarray(RF.alive_mask(x)), [1, 1, 1, 0, 0])

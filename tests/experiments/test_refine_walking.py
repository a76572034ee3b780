"""Refinement with the walking objective (docs/walking.md §10): the loss against its terms
computed by hand from the recorded nodes, the forward-mode gradient through the multi-step rollout
against central differences, every iterate certified on the gait's polytope, and the node record
leaving the rollout's results unchanged.

Small sizes: 3 mild starts (they all walk: no discrete event near them), k = 2 steps, T/64 RK4
steps, one compiled loss-and-gradient shared by the tests.
"""

import jax.numpy as jnp
import numpy as np
import optax
import pytest

from experiments.common import walk as W
from jaxacro import lmi
from jaxacro import refine as RF
from jaxacro import walking as Wk
from jaxacro.walking import gait as G
from jaxacro.walking import sweep as SW

K_STEPS = 2
WCFG = Wk.WalkConfig(n_per_step=64, max_steps=K_STEPS, record_nodes=True)
# weights chosen so that both terms are a sizeable part of the loss
CFG = Wk.WalkLossConfig(loss=RF.LossConfig(temp=0.3, w_track=0.3), walk=WCFG)
DELTAS = np.array([[0.04, -0.03], [0.05, 0.03], [-0.03, 0.05]])


@pytest.fixture(scope="module")
def setup(gait_256):
    g = gait_256  # G.solve_gait(n_steps=256) (tests/conftest.py)
    b = W.gait_builds(g, ("h2-sampling",))["h2-sampling"]
    _, mu = G.mu_samples(g, W.GAIT_N_MU)
    x0s = jnp.asarray(SW.initial_states(g, DELTAS))
    # plain gradient descent: θ' = θ − LR ∇L, so the step returns the gradient; the refinement
    # test passes the same optimizer to refine, which then runs this same compiled step
    step = RF.make_step(SGD, CFG, Wk.walk_loss, forward_mode=True)
    return g, b, mu, x0s, step


LR = 0.005
SGD = optax.sgd(LR)


def _loss_and_grad(setup, th):
    g, b, _, x0s, step = setup
    th = jnp.asarray(th)
    th1, _, value, aux, _ = step(th, SGD.init(th), jnp.asarray(b.K), g.walker, g, x0s)
    return float(value), aux, np.asarray(th - th1) / LR


def test_loss_equals_its_terms_computed_by_hand(setup):
    g, b, _, x0s, _ = setup
    r = Wk.walk_batch(g, jnp.asarray(b.K), x0s, None, WCFG, g.walker)
    assert np.all(np.asarray(r.completed))  # the mild starts walk
    tau, on = np.asarray(r.nodes.tau), np.asarray(r.nodes.active)
    # the recorded nodes give the rollout's own running peak of every step
    np.testing.assert_array_equal(np.max(np.abs(tau) * on, axis=-1), np.asarray(r.peak_tau))
    lc = CFG.loss
    a = lc.tau_cap * np.tanh(np.sqrt(tau**2 + lc.eps**2) / lc.tau_cap)
    z = a[on] / lc.temp
    peak = lc.temp * (z.max() + np.log(np.sum(np.exp(z - z.max()))))
    x = np.asarray(r.x_plus)
    ratio = np.sum((x[:, K_STEPS] - np.asarray(g.x0)) ** 2, 1) / np.sum(
        (x[:, 0] - np.asarray(g.x0)) ** 2, 1
    )
    track = np.mean(lc.fail_penalty * np.tanh(ratio / lc.fail_penalty))
    value, aux, _ = _loss_and_grad(setup, np.zeros(4))
    terms = (peak / lc.tau_scale, lc.w_track * track)
    assert min(terms) > 0.05 * sum(terms), terms
    np.testing.assert_allclose(value, sum(terms), rtol=1e-10, atol=0)
    np.testing.assert_allclose(float(aux.peak_smooth), peak, rtol=1e-10, atol=0)
    np.testing.assert_allclose(float(aux.track), track, rtol=1e-10, atol=0)
    assert float(aux.failed) == 0.0


def test_walking_gradient_matches_central_differences(setup):
    """Forward mode through the k-step hybrid rollout (touchdown located, impact, relabelling)
    against central differences of the loss in θ (K = K0 ⊙ (1 + θ))."""
    th0 = np.array([0.02, -0.01, 0.03, 0.01])
    _, _, grad = _loss_and_grad(setup, th0)
    assert np.all(np.isfinite(grad)) and np.max(np.abs(grad)) > 0
    h = 1e-6
    fd = np.zeros(4)
    for j in range(4):
        e = np.zeros(4)
        e[j] = h
        fd[j] = (_loss_and_grad(setup, th0 + e)[0] - _loss_and_grad(setup, th0 - e)[0]) / (2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-8 * np.max(np.abs(fd)))


def test_every_walking_iterate_is_certified_on_the_gait(setup):
    g, b, mu, x0s, _ = setup
    poly = b.polytope  # h2-sampling: the hull of the gait's μ(t)
    cset = lmi.Projector(poly.vertices, b.result.Q, b.result.Y, margin=2e-3, samples=mu)
    objective = Wk.walking_objective(g.walker, g, CFG)
    cfg = RF.RefineConfig(steps=2, print_every=0)
    out = RF.refine(b.result, x0s, cset, objective=objective, cfg=cfg, optimizer=SGD)
    step = RF.make_step(SGD, CFG, Wk.walk_loss, forward_mode=True)
    assert step is setup[4] and step._cache_size() == 1  # one compiled loss and gradient
    assert len(out.history) == 3
    assert any(not np.array_equal(h.K, out.K0) for h in out.history)  # it moved
    for h in out.history:
        assert np.isfinite(h.loss) and np.isfinite(h.grad_norm)
        cert = lmi.certify(np.asarray(h.K), poly.vertices, mu, Q=h.Q)  # independent, numpy
        assert cert.certified and cert.margin >= cset.margin - 5e-5
    assert out.history[out.best_it].loss == min(h.loss for h in out.history)


def test_node_record_leaves_the_rollout_unchanged(setup):
    g, b, _, x0s, _ = setup
    K = jnp.asarray(b.K)
    plain = Wk.walk_batch(g, K, x0s, None, Wk.WalkConfig(n_per_step=64, max_steps=K_STEPS))
    rec = Wk.walk_batch(g, K, x0s, None, WCFG, g.walker)
    assert plain.nodes is None and rec.nodes is not None
    for f in ("completed", "steps_survived"):
        np.testing.assert_array_equal(np.asarray(getattr(plain, f)), np.asarray(getattr(rec, f)))
    # the same arithmetic compiled into another program: equal up to XLA's fusion (5e-14 seen)
    for f in ("x_plus", "t_touchdown", "peak_tau", "scuff"):
        np.testing.assert_allclose(
            np.asarray(getattr(rec, f)), np.asarray(getattr(plain, f)), rtol=0, atol=1e-11
        )


def test_walk_loss_needs_the_node_record(setup):
    g, b, _, x0s, _ = setup
    from jaxacro.errors import InputError

    bad = CFG._replace(walk=Wk.WalkConfig(n_per_step=64, max_steps=K_STEPS))
    with pytest.raises(InputError, match="record_nodes"):
        Wk.walk_loss(jnp.asarray(b.K), g.walker, g, x0s, bad)


def test_experiment_flags():
    from experiments import refine as E
    from experiments.common import refine as RFS

    args = E.parse_args(["--out", "x"])
    assert args.objective == "step" and args.walk_steps == 4
    w = E.parse_args(["--objective", "walking", "--walk-steps", "3", "--quick", "--out", "x"])
    assert w.walk_steps == 3 and w.walk == RFS.WALK_STUDY_QUICK
    for bad in (["--objective", "run"], ["--walk-steps", "0"], ["--quick", "--walk-steps", "11"]):
        with pytest.raises(SystemExit):
            E.parse_args([*bad, "--out", "x"])

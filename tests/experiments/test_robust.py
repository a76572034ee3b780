"""walking.tuning (docs/robustness.md §4): the forward-mode gradient of the scorecard surrogate
against central differences of the same loss; every iterate of the tuning certified by the
independent lmi.certify; a target the projector cannot certify is refused; the same seeds give
the same result; training seeds are not the scorecard's; experiments.robustness --tune keeps the
robustness.json contract for the tuned designs.

Small sizes: 3 training cases (one per training level), 3 steps; one compiled step for the
whole module (the same loss config and batch shape everywhere)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import robustness as exp
from experiments.common import robustness as R
from experiments.common import walk as W
from jaxacro import designs as D
from jaxacro import gradient, lmi
from jaxacro.errors import InputError, LMIInfeasibleError
from jaxacro.walking import gait as Gt
from jaxacro.walking import tuning as RB

LEVELS = (("mismatch_m", 10), ("push_forward", 0.1), ("delay", 0.01))
K_STEPS = 3
SEED = 0


@pytest.fixture(scope="module")
def setup():
    mp = pytest.MonkeyPatch()
    mp.setattr(R, "TRAIN_LEVELS", LEVELS)
    g = W.default_gait(W.FULL["gait_n"])
    b = W.gait_builds(g, ["h2-box"])["h2-box"]
    _, mu = Gt.mu_samples(g, W.GAIT_N_MU)
    poly = D.polytope(R.TUNE_POLYTOPE, mu)
    step_min = float(0.1 * 2 * g.walker.l * np.sin(g.a))
    cases, cfg = R.training_cases(g, SEED, 1, K_STEPS, step_min)
    yield {
        "g": g,
        "b": b,
        "mu": mu,
        "poly": poly,
        "cases": cases,
        "cfg": cfg,
        "mp": mp,
        "step_min": step_min,
    }
    mp.undo()


def _projector(s):
    r = s["b"].result
    return lmi.Projector(s["poly"].vertices, r.Q, r.Y, margin=R.TUNE_MARGIN, samples=s["mu"])


def test_gradient_matches_central_differences(setup):
    s = setup
    g, cases, cfg = s["g"], s["cases"], s["cfg"]
    K0 = np.asarray(s["b"].K)
    obj = RB.robust_objective(g, cfg)
    vg = gradient.value_and_grad(
        lambda th: obj.loss_fn(jnp.asarray(K0) * (1 + th), obj.plant, g, cases, cfg),
        "forward",
        has_aux=True,
    )  # refine's gradient of this objective (refine.make_step)
    (value, aux), grad = jax.jit(vg)(jnp.zeros(4))
    assert float(aux.walked) > 0  # some case walks: the loss has a gradient to check
    loss = RB.robust_loss  # the primal, compiled on its own

    def f(th):
        return float(loss(jnp.asarray(K0 * (1 + th)), g, cases, cfg)[0])

    assert f(np.zeros(4)) == pytest.approx(float(value), rel=1e-12)
    h = 1e-5
    fd = np.array([(f(h * e) - f(-h * e)) / (2 * h) for e in np.eye(4)])
    np.testing.assert_allclose(np.asarray(grad), fd, rtol=1e-5, atol=1e-9 * np.abs(fd).max())
    assert np.all(np.abs(fd) > 0)


def test_every_iterate_certified_and_deterministic(setup):
    s = setup
    r = s["b"].result
    cfg = RB.TUNE._replace(steps=2, lr=0.05)
    a = RB.tune(s["g"], r, s["cases"], _projector(s), s["cfg"], cfg)
    assert len(a.history) == cfg.steps + 1
    for h in a.history:
        c = lmi.certify(np.asarray(h.K), s["poly"].vertices, s["mu"], Q=h.Q)
        assert c.certified and c.margin > 0, h.it
    assert lmi.certify(a.K, s["poly"].vertices, s["mu"], Q=a.Q).certified
    losses = [h.loss for h in a.history]
    assert a.history[a.best_it].loss == min(losses)
    np.testing.assert_array_equal(a.K, np.asarray(a.history[a.best_it].K))
    np.testing.assert_array_equal(a.K0, np.asarray(r.K))
    assert any(h.accepted for h in a.history[:-1])
    assert np.any(np.asarray(a.history[-1].K) != a.K0)  # the iterates moved
    b = RB.tune(s["g"], r, s["cases"], _projector(s), s["cfg"], cfg)
    np.testing.assert_array_equal(a.K, b.K)
    assert [h.loss for h in b.history] == losses


class _Refusing:
    """A projector whose answers are never certified (a gain 100 times the target, its Q), or
    whose SDP always fails (``fail``)."""

    def __init__(self, inner, fail=False):
        self.inner, self.fail = inner, fail

    def __getattr__(self, name):  # lmi_slack, margin, build_s: the inner projector's
        return getattr(self.inner, name)

    def project(self, K_t, Q=None):
        if self.fail:
            raise LMIInfeasibleError("projection SDP: infeasible (test)")
        p = self.inner.project(K_t, Q)
        return p._replace(K=100 * np.asarray(p.K))


@pytest.mark.parametrize("fail", [False, True], ids=["uncertified", "sdp_fails"])
def test_uncertified_target_is_refused(setup, fail):
    s = setup
    r = s["b"].result
    cset = _Refusing(_projector(s), fail)
    res = RB.tune(s["g"], r, s["cases"], cset, s["cfg"], RB.TUNE._replace(steps=2))
    assert not any(h.accepted for h in res.history[:-1])
    for h in res.history:
        np.testing.assert_array_equal(np.asarray(h.K), np.asarray(r.K))
    np.testing.assert_array_equal(res.K, np.asarray(r.K))
    assert res.best_it == 0


def test_start_must_be_certified(setup):
    s = setup
    r = s["b"].result
    with pytest.raises(InputError, match="not certified"):
        RB.tune(s["g"], (r.Q, -r.Y), s["cases"], _projector(s), s["cfg"], RB.TUNE._replace(steps=1))


def _numpy_group_fail(K, s):
    """F_c from the walk's raw output in numpy (independent of tuning's reductions): per case
    the mean over steps of p tanh(ρ/p) (completed) or p, over p; per criterion the mean."""
    g, cases, cfg = s["g"], s["cases"], s["cfg"]
    r = RB.sampled.walk_sampled_batch(
        g, jnp.asarray(K), cases.x0s, cases.d, cfg.u_max, cfg.step_min, cfg.walk
    )
    x, done, xs = np.asarray(r.x_plus)[:, 1:], np.asarray(r.completed), np.asarray(g.x0)
    rho = np.sum((x - xs) ** 2, axis=-1) / (cfg.on_cycle**2 * np.sum(xs**2))
    p = cfg.fail_penalty
    phi = np.where(done, p * np.tanh(rho / p), p).mean(axis=1) / p
    grp = np.asarray(cases.group)
    return np.array([phi[grp == c].mean() for c in range(grp.max() + 1)])


def test_per_criterion_guard(setup):
    """The guard is 0 at the start and w_guard Σ_c max(0, F_c − F_c⁰) elsewhere, F_c from the
    raw walks in numpy; some gain makes some criterion worse (so the term is tested non-zero)."""
    s = setup
    g, cases, cfg = s["g"], s["cases"], s["cfg"]
    crits = [c for c, *_ in LEVELS]
    assert R.train_criteria() == crits
    np.testing.assert_array_equal(np.asarray(cases.group), np.arange(len(crits)))
    K0 = np.asarray(s["b"].K)
    guarded = RB.guard_reference(K0, g, cases, cfg)
    F0 = _numpy_group_fail(K0, s)
    np.testing.assert_allclose(np.asarray(guarded.ref), F0, rtol=1e-12, atol=1e-15)
    v0, a0 = RB.robust_loss(jnp.asarray(K0), g, guarded, cfg)
    u0, _ = RB.robust_loss(jnp.asarray(K0), g, cases, cfg)
    assert float(a0.guard) == 0.0 and abs(float(a0.worst)) < 1e-15
    assert float(v0) == pytest.approx(float(u0), rel=1e-14)
    seen = 0.0
    for f in (0.7, 1.4, 0.5):
        K = K0 * f
        v, a = RB.robust_loss(jnp.asarray(K), g, guarded, cfg)
        u, _ = RB.robust_loss(jnp.asarray(K), g, cases, cfg)
        excess = _numpy_group_fail(K, s) - F0
        want = float(np.sum(np.maximum(excess, 0.0)))
        assert float(a.guard) == pytest.approx(want, rel=1e-10, abs=1e-14)
        assert float(a.worst) == pytest.approx(float(excess.max()), rel=1e-10, abs=1e-14)
        assert float(v) == pytest.approx(float(u) + cfg.w_guard * want, rel=1e-12)
        seen = max(seen, want)
    assert seen > 1e-3


def test_select_iterate(monkeypatch):
    """The kept iterate: the best mean validation success among those within Z_TOL standard
    errors of the reference on every criterion (the start by default); else the smallest total
    shortfall in standard errors. gap_z against the two-sample binomial statistic written out
    (and the scorecard's score gap over its standard error, the same number)."""
    monkeypatch.setattr(R, "TRAIN_LEVELS", (("a", 1), ("a", 2), ("b", 1)))  # a: 2 levels, b: 1
    n = 64
    val = np.array([[0.5, 0.5, 0.5], [0.9, 0.9, 0.4], [0.6, 0.6, 0.49], [0.7, 0.2, 0.9]])
    np.testing.assert_allclose(R.criterion_means(val[1]), [0.9, 0.4])
    z = R.gap_z(val, val[0], n)
    # row 1 on a: gap sum −0.8 over variance sum 0.25 + 0.25 + 0.09 + 0.09; on b: 0.1 over 0.49
    assert z[1, 0] == pytest.approx(-0.8 / np.sqrt(0.68 / n), rel=1e-12)
    assert z[1, 1] == pytest.approx(0.1 / np.sqrt(0.49 / n), rel=1e-12)  # 1.14 SE
    assert z[2, 1] == pytest.approx(0.01 / np.sqrt((0.25 + 0.49 * 0.51) / n), rel=1e-12)
    # as the scorecard tests it: (score gap) / (its standard error), score = mean over levels
    se_a = np.sqrt((0.25 + 0.25 + 0.21 + 0.16) / n) / 2
    assert z[3, 0] == pytest.approx((0.5 - 0.45) / se_a, rel=1e-12)  # 0.86 SE
    assert R.select_iterate(val, n, z_tol=0.5) == 2  # row 1 trails on b, row 3 on a, > 0.5 SE
    assert R.select_iterate(val, n, z_tol=2.0) == 3  # every row qualifies: row 3's mean 0.675
    assert R.select_iterate(val[[0, 1]], n, z_tol=0.5) == 0
    np.testing.assert_allclose(
        R.shortfall(val[1], val[0], n, 0.5), 0.1 / np.sqrt(0.49 / n) - 0.5, rtol=1e-8
    )
    # a level at 0 or 1: p clipped to 1/(2n) (a gap of 1 on a level of a deterministic 1)
    zc = R.gap_z(np.array([0.0, 1.0, 1.0]), np.ones(3), n)
    lo = 0.5 / n
    assert zc[0, 0] == pytest.approx(1.0 / np.sqrt(4 * lo * (1 - lo) / n), rel=1e-12)
    assert zc[0, 1] == 0.0
    # against a reference no row reaches: the smallest total shortfall
    ref = np.array([0.9, 0.9, 0.9])
    short = R.shortfall(val, ref, n, 0.5)
    assert np.all(short > 0) and R.select_iterate(val, n, ref) == int(np.argmin(short))
    # the ratchet: row 1 has the smallest total shortfall against ref2 but gives up b, which
    # row 0 meets; keep_met refuses it and takes row 2 (closer on a, b kept)
    ref2 = np.array([0.9, 0.9, 0.5])
    s2 = R.shortfall(val, ref2, n, 0.5)
    assert np.argmin(s2) == 1 and s2[2] < s2[0] < s2[3]
    assert R.select_iterate(val, n, ref2, 0.5) == 1
    assert R.select_iterate(val, n, ref2, 0.5, keep_met=True) == 2
    assert R.select_iterate(val[[0, 1]], n, ref2, 0.5, keep_met=True) == 0
    # the reference: per criterion the levels of the design best on it
    r, best = R.reference_levels(val)
    np.testing.assert_array_equal(best, [1, 3])
    np.testing.assert_array_equal(r, [0.9, 0.9, 0.9])
    # the reference design chosen on other draws (every level of the criterion): design 0 on a
    # although design 1 is best on a's validation levels; the levels are design 0's on a
    choice = [("a", 1, 9, 4), ("a", 2, 9, 4), ("a", 3, 9, 4), ("b", 1, 9, 4)]
    best_c = R.reference_design([[0.9, 0.9, 0.9, 0.1], [0.1, 0.1, 0.1, 0.2]], choice)
    np.testing.assert_array_equal(best_c, [0, 1])
    r, _ = R.reference_levels(val[[0, 1]], best_c)
    np.testing.assert_array_equal(r, [0.5, 0.5, 0.4])
    # starts per level: each level's variance over its own n (the frontier measured more finely)
    nl = np.array([32, 64, 192])
    z = R.gap_z(val, val[0], nl)
    assert z[1, 0] == pytest.approx(-0.8 / np.sqrt(0.34 / 32 + 0.34 / 64), rel=1e-12)
    assert z[1, 1] == pytest.approx(0.1 / np.sqrt(0.49 / 192), rel=1e-12)
    np.testing.assert_array_equal(R.gap_z(val, val[0], np.full(3, n)), R.gap_z(val, val[0], n))


def test_search_targets_and_candidates(setup):
    """The search's targets are K0 · exp(spread · z) with z from the seed (signs kept, the same
    seed the same targets); every candidate it keeps is certified by the independent
    lmi.certify on the hull vertex LMIs, and its incumbent is select_iterate's choice."""
    s = setup
    K0 = np.asarray(s["b"].K)
    t = R.search_targets(K0, 5, 0.1, 7)
    np.testing.assert_array_equal(t, R.search_targets(K0, 5, 0.1, 7))
    assert np.all(np.sign(t) == np.sign(K0)) and not np.allclose(t, R.search_targets(K0, 5, 0.1, 8))
    z = np.log(t / K0) / 0.1
    np.testing.assert_allclose(z, np.random.default_rng(7).standard_normal((5, 4)), rtol=1e-12)
    size = {"search_n": 3, "search_spread": (0.15,), "n_valid": 64}
    L = len(R.TRAIN_LEVELS)  # LEVELS: one level per criterion

    def score(Ks):  # a stand-in validation: one level likes a larger |k1|, one a smaller
        k = np.abs(np.asarray(Ks)[:, 0]) / abs(K0[0])
        return np.stack([0.5 + 0.1 * (k - 1), 0.5 - 0.01 * (k - 1), np.full_like(k, 0.5)], 1)

    (K, Q, v), rounds = R.search(
        _projector(s),
        K0,
        s["b"].result.Q,
        score([K0])[0],
        SEED,
        size,
        score,
        None,
        size["n_valid"],
        lambda m: None,
    )
    (r,) = rounds
    assert r["seed"] == SEED + R.SEARCH_SEED_OFFSET and len(r["targets"]) == 3 and len(r["K"]) >= 1
    for k in r["K"]:  # an independent Lyapunov matrix for each candidate
        assert lmi.lyapunov_for_gain(np.asarray(k), s["poly"].vertices, s["mu"]) is not None
    assert lmi.certify(K, s["poly"].vertices, s["mu"], Q=Q).certified
    val = np.asarray(r["validation"])
    assert val.shape == (1 + len(r["K"]), L)
    assert r["kept"] == R.select_iterate(val, size["n_valid"], keep_met=R.KEEP_MET)
    np.testing.assert_array_equal(v, val[r["kept"]])


def test_validation_and_choice_levels():
    """The validation draws: TRAIN_LEVELS with n_valid times each level's multiplier starts and
    validation_seeds; the choice draws: every scorecard level of the training criteria, seeds of
    their own (neither the scorecard's, the training's nor the validation's)."""
    v = R.validation_levels(SEED, 64)
    assert [(c, x) for c, x, *_ in v] == [(c, x) for c, x, *_ in R.TRAIN_LEVELS]
    assert [s for _, _, s, _ in v] == R.validation_seeds(SEED)
    np.testing.assert_array_equal(
        R.level_counts(v), [64 * (m[0] if m else 1) for _, _, *m in R.TRAIN_LEVELS]
    )
    c = R.choice_levels(SEED, 16)
    assert [(a, x) for a, x, *_ in c] == [
        (a, x) for a in R.train_criteria() for x in R.CRITERIA[a].levels
    ]
    seeds = {s for _, _, s, _ in c}
    assert len(seeds) == len(c) and set(R.level_counts(c)) == {16}
    assert not seeds & {SEED, *R.training_seeds(SEED), *R.validation_seeds(SEED)}


def test_validate_bookkeeping(setup):
    """validate on levels of different sizes and compiled groups (one batch) gives every gain
    and level what that gain walked alone on that level gives."""
    s = setup
    g, K0 = s["g"], np.asarray(s["b"].K)
    Ks = np.stack([K0, 0.6 * K0, 1.5 * K0])
    step_min = s["step_min"]
    levels = [("mismatch_m", 30, 11, 8), ("delay", 0.03, 13, 3), ("velocity_noise", 0.5, 14, 8)]
    val = R.validate(g, Ks, levels, K_STEPS, step_min, quick=False)
    assert val.shape == (3, 3) and len(np.unique(val)) > 2  # the gains differ on these draws
    for j, lv in enumerate(levels):
        for i in range(3):
            alone = R.validate(g, Ks[i : i + 1], [lv], K_STEPS, step_min, quick=False)
            assert alone[0, 0] == val[i, j] and val[i, j] * lv[3] % 1 == 0


def test_training_seeds_are_not_the_scorecards(setup):
    s = setup
    for seed in (0, 3, 17):
        assert seed not in R.training_seeds(seed)
        assert len(set(R.training_seeds(seed))) == len(R.TRAIN_LEVELS)
    held = R.starts(s["g"], 1, SEED)
    x = np.asarray(s["cases"].x0s)
    assert not np.any(np.all(x == held[0], axis=1))  # no training start is a scorecard start
    assert len({tuple(v) for v in x}) == x.shape[0]  # one start per level


@pytest.fixture(scope="module")
def tuned_run(setup, tmp_path_factory):
    out = tmp_path_factory.mktemp("robust_tune")
    mp = pytest.MonkeyPatch()
    mp.setitem(R.QUICK, "n_starts", 6)  # ≥ N_CASES: case s is start s
    mp.setitem(R.QUICK, "n_steps", K_STEPS)
    quick = {
        "n_per_level": 1,
        "walk_steps": K_STEPS,
        "steps": 1,
        "lr": 0.02,
        "n_valid": 2,
        "search_n": 2,
        "search_spread": (0.15,),
        "restarts": ((0.05,),),
    }
    mp.setattr(R, "TUNE_QUICK", quick)
    mp.setattr(R, "TUNE_STARTS", ("h2-box",))
    try:
        args = ["--quick", "--tune", "--design", "h2-box", "--criterion", "delay", "terrain"]
        exp.main([*args, "--out", str(out)])
    finally:
        mp.undo()
    return out, json.loads((out / "robustness.json").read_text())


def test_tune_keeps_the_json_contract(tuned_run):
    out, d = tuned_run
    assert set(d["designs"]) == {"h2-box", "h2-box-robust"}
    t = d["designs"]["h2-box-robust"]
    assert {"K", "tuned", "certificate", "by_criterion", "score"} <= set(t) and t["tuned"]
    assert "hull" in t["certificate"] and "h2-box" in t["certificate"]
    assert set(t["by_criterion"]) == {"delay", "terrain"}
    for name, c in t["by_criterion"].items():
        assert len(c["success"]) == len(c["on_cycle"]) == len(d["criteria"][name]["levels"])
        assert c["score"] == pytest.approx(np.mean(c["success"]))
    assert t["score"] == pytest.approx(np.mean([c["score"] for c in t["by_criterion"].values()]))
    assert {c["criterion"] for c in d["cases"] if c["design"] == "h2-box-robust"} == {
        "delay",
        "terrain",
    }
    run = d["tuning"]["runs"]["h2-box-robust"]
    assert d["seed"] not in d["tuning"]["train_seeds"] and d["tuning"]["eval_seed"] == d["seed"]
    g = W.default_gait(W.FULL["gait_n"])
    _, mu = Gt.mu_samples(g, W.GAIT_N_MU)
    poly = D.polytope("hull", mu)
    np.testing.assert_array_equal(run["K"], t["K"])
    # the first search and the restart each end in their last round's kept row; the end point
    # kept is select_iterate's among them against the reference
    searches = [run["search"], *run["restarts"]]
    assert [len(x) for x in searches] == [1, 1]
    ends = np.array([x[-1]["validation"][x[-1]["kept"]] for x in searches])
    tr = d["tuning"]
    best, n_val = np.asarray(tr["reference"]["best"]), np.asarray(tr["validation_starts"])
    assert run["search_kept"] == R.select_iterate(ends, n_val, best)
    end_K = [x[-1]["K"][x[-1]["kept"] - 1] if x[-1]["kept"] else run["K_start"] for x in searches]
    # the descent starts from the kept end point
    np.testing.assert_allclose(run["K0"], end_K[run["search_kept"]], rtol=1e-9)
    assert lmi.certify(np.asarray(t["K"]), poly.vertices, mu, Q=np.asarray(run["Q"])).certified
    md = (out / "robustness.md").read_text()
    assert "Certified start h2-box vs tuned h2-box-robust" in md
    assert "h2-box-robust: overall" in md

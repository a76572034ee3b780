"""Refinement that keeps the saturation certificate (docs/saturation.md §6): the projector's
extra constraints are never bypassed, every iterate carries the sector certificate of the δ-box,
bad flags are one-line errors.

Small sizes: the prism (6 vertices), 4 training cases, 3 iterations, short rollouts.
"""

import numpy as np
import pytest

from experiments import common as C
from jaxacro import lmi, polytopes, rollout, satcert
from jaxacro import reference as R
from jaxacro import refine as RF
from jaxacro.errors import InputError
from jaxacro.model import DEFAULT_PARAMS
from tests.support.table1_gains import GAINS

U_MAX = 10.0
N_STEPS = 256  # as tests/lib/test_refine.py: short training rollouts


@pytest.fixture(scope="module")
def setup():
    """h2-box's sector certificate on the prism at ±10 Nm and a projector that keeps its box."""
    ref = C.reference(DEFAULT_PARAMS)
    _, mu = R.mu_samples(ref, 129)
    prism = polytopes.prism(mu).vertices
    J = satcert.initial_error_map(ref)
    sat = satcert.saturation_model(ref, U_MAX)
    K0 = np.array(GAINS["h2-box"])
    sec = satcert.certify_sector(K0, prism, J, sat, samples=mu).require()
    keep = RF.SectorRegion.of(sec, prism, J, sat, sec.radius, mu)
    Q0 = np.linalg.inv(sec.P)
    cset = lmi.Projector(prism, Q0, K0 @ Q0, samples=mu, extra=keep.constraints())
    return {
        "ref": ref,
        "mu": mu,
        "prism": prism,
        "J": J,
        "sat": sat,
        "K0": K0,
        "sec": sec,
        "keep": keep,
        "Q0": Q0,
        "cset": cset,
    }


def _independent_sector_check(s, K, Q, G, T, radius):
    """The sector conditions re-derived with numpy at every vertex (5×5 blocks, P = Q⁻¹),
    written out here rather than through satcert.check."""
    from jaxacro.errordyn import B_ERR, error_matrices

    P = np.linalg.inv(Q)
    P = 0.5 * (P + P.T)
    b = B_ERR[:, 0]
    worst = -np.inf
    for A in error_matrices(s["prism"]) + B_ERR @ K[None]:
        M = np.block(
            [
                [A.T @ P + P @ A + s["keep"].rate * P, (-P @ b + G * T)[:, None]],
                [(-P @ b + G * T)[None, :], np.array([[-2.0 * T]])],
            ]
        )
        t = 1.0 / np.sqrt(np.abs(np.diag(M)))  # congruence to unit diagonal (signs kept)
        worst = max(worst, float(np.max(np.linalg.eigvalsh(M * np.outer(t, t)))))
    h = K - G
    inclusion = float(np.sqrt(h @ Q @ h)) / s["sat"].w_limit
    corners = max(radius**2 * float(v @ P @ v) for v in (s["J"] @ [[1, 1], [1, -1]]).T)
    return worst, inclusion, corners


def test_projection_with_region_constraints_never_skips_the_sdp(setup):
    """A target that the current Q certifies for the vertex decay, where that Q does not carry
    the box: the old shortcut returned (K_t, Q) unchanged; the projection must run the SDP and
    return a (K, Q) that carries the sector certificate of the box."""
    s = setup
    K_t = s["K0"] * np.array([1.0, 1.0, 1.0, 1.003])
    Q = 4.0 * s["Q0"]  # the same decay certificate (the vertex LMIs are homogeneous in Q) ...
    pr = s["cset"]
    assert pr.lmi_slack(K_t, Q) > 0  # ... so the shortcut's condition holds
    stale = s["keep"].check(K_t, Q, s["sec"].G, s["sec"].T)
    assert not stale.certified and stale.inclusion > 1.5  # but E = {eᵀQ⁻¹e ≤ 1} saturates
    p = pr.project(K_t, Q)
    assert p.sdp
    G, T = s["keep"].multiplier(p, pr.basis)
    chk = s["keep"].check(p.K, p.Q, G, T)
    assert chk.certified and chk.corners <= 1.0 and chk.inclusion <= 1.0
    worst, inc, cor = _independent_sector_check(s, p.K, p.Q, G, T, s["sec"].radius)
    assert worst < 0 and inc <= 1.0 and cor <= 1.0
    assert lmi.certify(p.K, s["prism"], s["mu"], Q=p.Q).certified
    # without extra constraints the shortcut (and the published arithmetic) is unchanged
    plain = lmi.Projector(s["prism"], s["Q0"], s["K0"] @ s["Q0"], samples=s["mu"])
    q = plain.project(K_t, Q)
    assert not q.sdp and np.array_equal(q.K, K_t) and np.array_equal(q.Q, Q) and q.extra is None


def test_projected_gain_keeps_the_box_far_from_the_start(setup):
    """A target 3% away that loses the box: the projected gain keeps it (numpy)."""
    s = setup
    K_t = s["K0"] * np.array([1.0, 1.03, 1.0, 1.0])
    assert satcert.certify_sector(K_t, s["prism"], s["J"], s["sat"]).radius < s["sec"].radius
    p = s["cset"].project(K_t, s["Q0"])
    G, T = s["keep"].multiplier(p, s["cset"].basis)
    worst, inc, cor = _independent_sector_check(s, p.K, p.Q, G, T, s["sec"].radius)
    assert worst < 0 and inc <= 1.0 and cor <= 1.0
    again = satcert.certify_sector(p.K, s["prism"], s["J"], s["sat"]).require()
    assert again.radius >= s["sec"].radius * (1 - 1e-3)  # certify_sector's own optimum, 3 passes


def test_short_refinement_keeps_the_box_at_every_iterate(setup):
    s = setup
    ref = s["ref"]
    x0s = rollout.initial_state(ref, RF.sample_deltas(4, 3))
    objective = RF.Objective.one_step(ref.params, ref, RF.LossConfig(n_steps=N_STEPS))
    start = (s["Q0"], s["K0"] @ s["Q0"])
    cfg = RF.RefineConfig(steps=3, lr=0.05, print_every=0)
    out = RF.refine(start, x0s, s["cset"], objective=objective, cfg=cfg, keep=s["keep"])
    assert len(out.history) == 4 and all(h.sdp for h in out.history[:-1])
    assert sum(h.accepted for h in out.history[:-1]) >= 1
    for h in out.history:
        K, Q = np.asarray(h.K), h.Q
        G, T = h.sector
        assert h.region.certified
        worst, inc, cor = _independent_sector_check(s, K, Q, G, T, s["sec"].radius)
        assert worst < 0 and inc <= 1.0 and cor <= 1.0
        assert lmi.certify(K, s["prism"], s["mu"], Q=Q).certified
    # a projector without the constraints cannot keep the box
    plain = lmi.Projector(s["prism"], s["Q0"], s["K0"] @ s["Q0"])
    with pytest.raises(InputError, match="extra"):
        RF.refine(start, x0s, plain, objective=objective, keep=s["keep"])


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--certify-saturation", "-1"], ["--certify-saturation", "positive"]),
        (["--certify-saturation", "nan"], ["--certify-saturation", "finite"]),
        (["--certify-saturation", "10", "--region", "0"], ["--region", "positive"]),
        (["--region", "0.1"], ["--region", "--certify-saturation"]),
        (["--certify-saturation", "0.5"], ["u_max", "peak torque"]),  # below max|τ_ref|
    ],
)
def test_bad_saturation_flags_are_one_line_errors(tmp_path, capsys, argv, words):
    from experiments import refine as E
    from experiments.common import cli

    with pytest.raises(SystemExit) as exc:
        cli.run(E.main, ["--quick", *argv, "--out", str(tmp_path / "o")])
    assert exc.value.code != 0
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    last = err[-1]
    assert all(w in last for w in words), last
    # the message is one line: argparse's after its usage lines, cli.run's alone
    assert last.startswith(("usage:", "python -m", "error:")) or ": error:" in last


@pytest.mark.slow
def test_experiment_keeps_the_box_and_writes_the_new_keys(tmp_path, setup):
    """experiments.refine --certify-saturation on the prism: R = 0.2 is infeasible, the tuning
    runs at the start's radius, every iterate is certified, and the tuned gain's certificate
    (P, G, T from the JSON) re-checks with numpy for a box at least as large as the start's."""
    import json

    from experiments import refine as E

    argv = ["--quick", "--start", "h2-box", "--polytope", "prism", "--iterations", "2"]
    argv += ["--train", "4", "--heldout", "6", "--certify-saturation", "10", "--region", "0.2"]
    E.main(argv + ["--out", str(tmp_path)])
    doc = json.loads((tmp_path / "refine.json").read_text())
    assert {"start", "tuned", "history", "starts"} <= set(doc)  # the old keys are kept
    c = doc["saturation_certificate"]
    assert c == doc["starts"]["h2-box"]["saturation_certificate"]
    assert not c["feasible"] and c["region"] == c["start_radius"] < 0.2
    assert c["largest_certifiable_region_any_gain"] >= c["start_radius"]
    assert c["certified_every_iterate"] and all(c["history"]["certified"])
    assert len(c["history"]["corners"]) == 3 and max(c["history"]["corners"]) <= 1.0
    assert c["tuned_radius"] >= c["start_radius"] and c["keeps_start_radius"]
    vertices = np.asarray(doc["polytope"]["vertices"])
    s = dict(setup, prism=vertices)
    t = c["tuned"]
    K = np.asarray(doc["tuned"]["K"])
    Q = np.linalg.inv(np.asarray(t["P"]))
    worst, inc, cor = _independent_sector_check(s, K, Q, np.asarray(t["G"]), t["T"], c["region"])
    assert worst < 0 and inc <= 1.0 and cor <= 1.0
    assert "keeps the saturation certificate" in (tmp_path / "refine.md").read_text()

"""The study behind ``experiments.refine``: certified vs tuned gains (docs/method.md §9) —
refine each start with :func:`jaxacro.refine.refine`, evaluate start and tuned gain on held-out
initial errors, write DIR/refine.json, DIR/refine.md and the figures."""

from __future__ import annotations

import time
from pathlib import Path
from typing import NamedTuple

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from experiments import common as C  # noqa: E402
from experiments.common import cli  # noqa: E402
from jaxacro import designs as D  # noqa: E402
from jaxacro import lmi, polytopes, projection, rollout, satcert  # noqa: E402
from jaxacro import reference as R  # noqa: E402
from jaxacro import refine as RF  # noqa: E402

# ----------------------------------------------------------------------------------------------
# The study's presets


class StudyConfig(NamedTuple):
    """The certified-vs-tuned comparison around :func:`jaxacro.refine.refine` (docs/method.md §9).

    starts: the H2 designs refined (names of :mod:`jaxacro.designs`), the first is the main one;
    polytope: whose vertex LMIs every iterate satisfies; margin: the decay rate γ [1/s];
    n_train, n_heldout: training and held-out batches; seed: training seed (held-out: seed + 1);
    delta_bound: δ ~ U[−bound, bound]²; u_max: the saturation level of the saturated
    evaluation [Nm]; rho: the success criterion's ρ (docs/method.md §7);
    steps: iterations.
    """

    starts: tuple = ("h2-sampling", "h2-prism", "h2-box")
    polytope: str = "hull"
    margin: float = 2e-3
    n_train: int = 64
    n_heldout: int = 256
    seed: int = 0
    delta_bound: float = 0.2
    u_max: float = 10.0
    rho: float = 1.0
    steps: int = RF.RefineConfig().steps


STUDY = StudyConfig()
"""The published comparison (README "Certified vs tuned")."""

STUDY_QUICK = StudyConfig(starts=("h2-sampling",), n_train=32, n_heldout=128, steps=30)
"""The small version (``--quick``)."""

WALK_STUDY = StudyConfig(starts=("h2-sampling", "h2-box"), n_train=32, steps=30)
"""The walking objective's comparison (docs/walking.md §10): starts designed on the gait's μ(t),
training and held-out initial errors at the start of a step (δ on the gait's velocities)."""

WALK_STUDY_QUICK = StudyConfig(starts=("h2-sampling",), n_train=16, n_heldout=64, steps=10)
"""The small version of :data:`WALK_STUDY` (``--quick``, the main job's quick run)."""


def evaluate(plant, ref, K, x0s, u_max=None, rho=C.RHO):
    """Per-case peak |τ2| (up to a failure), success (docs/method.md §7) and the final error
    ratios on a batch; saturated runs locate the clip switches as the simulations."""
    cfg = rollout.RolloutConfig(locate_switches=u_max is not None)
    tr = rollout.rollout_batch(plant, ref, np.asarray(K), x0s, cfg=cfg, u_max=u_max)
    alive = np.asarray(RF.alive_mask(tr.x))
    peak = np.max(np.abs(np.asarray(tr.tau)) * alive, axis=1)
    x = np.asarray(tr.x)
    x_ref = np.asarray(C.reference_on(ref, np.array([0.0, ref.T])))
    x0_err = np.max(np.abs(x[:, 0] - x_ref[0]), axis=1)
    xT_err = np.max(np.abs(x[:, -1] - x_ref[-1]), axis=1)
    e = np.asarray(tr.e)
    e_ratio = np.linalg.norm(e[:, -1], axis=1) / np.linalg.norm(e[:, 0], axis=1)
    failed = np.asarray(tr.flags.failed)
    success = np.asarray(rollout.tracks(failed, xT_err, x0_err, rho))
    return {
        "peak": peak,
        "success": success,
        "final_error": xT_err,
        "ratio": xT_err / x0_err,
        "e_ratio": e_ratio,
        "failed": failed,
        "traj": tr,
    }


def lowest_saturation(plant, ref, K, x0s, rho=C.RHO, u_lo=2.0, n_grid=16):
    """Smallest u_max [Nm] such that every case succeeds at every level ≥ it: a geometric grid
    from u_lo to the unsaturated peak, then ``experiments.saturation.lowest_level`` (bisection
    between the last failing and the first passing level); None if the unsaturated batch fails."""

    def ok(u):
        return {"umax": u, "ok": bool(np.all(evaluate(plant, ref, K, x0s, u, rho)["success"]))}

    top = ok(None)
    if not top["ok"]:
        return None
    u_hi = float(np.max(evaluate(plant, ref, K, x0s, None, rho)["peak"]))
    levels = np.geomspace(u_lo, max(u_hi, 1.01 * u_lo), n_grid)
    grid = [ok(float(u)) for u in levels] + [top]
    res = C.lowest_level(grid, "ok", ok)
    return None if res is None else float(res["level"])


def outside_check(K, vertices, eps=1e-6):
    """A plain quadratic-stability check as an outside checker would write it, independent of
    the refinement's Q: find P ⪰ I with (A_i + BK)ᵀP + P(A_i + BK) ⪯ −eps·I at every vertex
    (cvxpy + CLARABEL, unscaled), then recompute the eigenvalues with numpy."""
    import cvxpy as cp

    from jaxacro.errordyn import B_ERR, error_matrices

    K = np.asarray(K, dtype=np.float64).reshape(1, 4)
    Acl = error_matrices(np.asarray(vertices)) + B_ERR @ K
    P = cp.Variable((4, 4), symmetric=True)
    cons = [P >> np.eye(4)] + [A.T @ P + P @ A << -eps * np.eye(4) for A in Acl]
    prob = cp.Problem(cp.Minimize(0), cons)
    try:
        prob.solve(solver=cp.CLARABEL)
    except cp.error.SolverError as err:
        return {"status": f"solver error: {err}", "passed": False}
    if P.value is None:
        return {"status": prob.status, "passed": False}
    Pv = 0.5 * (P.value + P.value.T)
    M = np.swapaxes(Acl, -1, -2) @ Pv + Pv @ Acl
    max_eig = float(np.max(np.linalg.eigvalsh(M)))
    min_p = float(np.min(np.linalg.eigvalsh(Pv)))
    return {
        "status": prob.status,
        "max_eig": max_eig,
        "min_eig_P": min_p,
        "passed": bool(max_eig < 0 and min_p > 0),
    }


def _heldout_record(ev, ev_sat, low, u_max):
    def rec(e):
        return {
            "peak_tau_mean": float(np.mean(e["peak"])),
            "peak_tau_max": float(np.max(e["peak"])),
            "peak_tau_median": float(np.median(e["peak"])),
            "peak_tau_mean_success": (
                float(np.mean(e["peak"][e["success"]])) if np.any(e["success"]) else None
            ),
            "success_rate": float(np.mean(e["success"])),
            "failure_rate": float(np.mean(e["failed"])),
            "final_error_mean": float(np.mean(e["final_error"])),  # ‖x(T) − x_ref(T)‖∞
            "final_error_ratio_mean": float(np.mean(e["ratio"])),
            "final_xi_error_mean": float(np.mean(e["e_ratio"])),
            "touches_saturation": int(np.sum(e["peak"] >= u_max)),
        }

    out = rec(ev)
    out["lowest_saturation"] = low
    out["saturated"] = rec(ev_sat) | {"u_max": u_max}
    return out


class SaturationSetting(NamedTuple):
    """``--certify-saturation U --region R``: the model at ±U Nm, e(0) = J δ, the requested R
    and the largest radius any linear gain certifies on the polytope (``satcert.design``)."""

    u_max: float
    region: float
    sat: satcert.SaturationModel
    J: np.ndarray
    largest_any_gain: float
    design_s: float


def saturation_setting(ref, mus, poly, u_max, region, log) -> SaturationSetting:
    """The saturation model (one-line InputError if ±u_max cannot carry the reference) and
    the synthesis's radius on the polytope."""
    sat = satcert.saturation_model(ref, u_max)
    J = satcert.initial_error_map(ref)
    t0 = time.perf_counter()
    syn = satcert.design(poly.vertices, J, sat, samples=mus)
    r_any = float(syn.radius) if syn.certified else 0.0
    dt = time.perf_counter() - t0
    log(
        f"±{u_max:g} Nm: the largest sector-certified δ-box of any linear gain on the "
        f"{poly.name} is r = {r_any:.4f} (satcert.design, {dt:.0f} s); requested R = {region:g}"
    )
    return SaturationSetting(float(u_max), float(region), sat, J, r_any, dt)


def _saturation_start(name, res, poly, mus, ss: SaturationSetting, log):
    """The start's sector certificate, the radius tuned at (R, or the start's radius where R
    exceeds it) and the refinement's constraint; (certificate, keep, Q0, Y0)."""
    t0 = time.perf_counter()
    sec = satcert.certify_sector(res.K, poly.vertices, ss.J, ss.sat, samples=mus).require()
    region = min(ss.region, sec.radius)
    log(
        f"[{name}] start: sector-certified δ-box r = {sec.radius:.4f} at ±{ss.u_max:g} Nm "
        f"({time.perf_counter() - t0:.0f} s); "
        + (
            f"tuning at R = {region:.4f}"
            if region == ss.region
            else f"R = {ss.region:g} is infeasible for this start, tuning at its r = {region:.4f}"
        )
    )
    keep = RF.SectorRegion.of(sec, poly.vertices, ss.J, ss.sat, region, mus)
    Q0 = np.linalg.inv(sec.P)
    return sec, keep, 0.5 * (Q0 + Q0.T), res.K @ Q0


def _radius_of(K, Q, mult, keep, cert):
    """The certified δ-box radius of an iterate: the larger of its own ellipsoid's (P = Q⁻¹,
    multiplier G, T; re-checked with numpy at that radius) and ``certify_sector``'s."""
    P = np.linalg.inv(Q)
    own = (1.0 - satcert.RADIUS_SHRINK) * satcert.box_radius(P, keep.J)
    chk = satcert.check(K, P, keep.vertices, keep.J, keep.sat, keep.rate, own, *mult, keep.samples)
    own = own if chk.certified else 0.0
    return max(own, cert.radius if cert.certified else 0.0), own


def _saturation_record(sec, keep, out, ss: SaturationSetting, poly, mus, log):
    """refine.json's ``saturation_certificate`` of one start."""
    t0 = time.perf_counter()
    tuned = satcert.certify_sector(out.K, poly.vertices, ss.J, ss.sat, samples=mus)
    best = out.history[out.best_it]
    r_tuned, r_own = _radius_of(out.K, out.Q, best.sector, keep, tuned)
    hist = out.history
    every = all(h.region is not None and h.region.certified for h in hist)
    every_decay = all(
        lmi.certify(np.asarray(h.K), poly.vertices, mus, Q=h.Q).certified for h in hist
    )
    log(
        f"saturation certificate at ±{ss.u_max:g} Nm: start r = {sec.radius:.4f}, tuned r = "
        f"{r_tuned:.4f} (own P {r_own:.4f}, certify_sector {tuned.radius:.4f}); every iterate "
        f"certified for R = {keep.region:.4f}: {every and every_decay} "
        f"({time.perf_counter() - t0:.0f} s)"
    )

    def cert_rec(c):
        return {"P": c.P, "G": c.G, "T": c.T, "radius": c.radius, "status": c.status}

    return {
        "u_max": ss.u_max,
        "region_requested": ss.region,
        "region": keep.region,
        "feasible": bool(ss.region <= sec.radius),
        "largest_certifiable_region": float(sec.radius),
        "largest_certifiable_region_any_gain": ss.largest_any_gain,
        "start_radius": float(sec.radius),
        "tuned_radius": float(r_tuned),
        "tuned_radius_own_P": float(r_own),
        "tuned_radius_certify_sector": float(tuned.radius),
        "keeps_start_radius": bool(r_tuned >= sec.radius),
        "certified_every_iterate": bool(every and every_decay),
        "rate": keep.rate,
        "w_limit": ss.sat.w_limit,
        "model": ss.sat.model,
        "J": ss.J,
        "start": cert_rec(sec),
        "tuned": {"P": np.linalg.inv(out.Q), "G": best.sector[0], "T": best.sector[1]}
        | {"certify_sector": cert_rec(tuned)},
        "history": {
            "certified": [bool(h.region.certified) for h in hist],
            "corners": [float(h.region.corners) for h in hist],
            "inclusion": [float(h.region.inclusion) for h in hist],
            "rate_vertices": [float(h.region.rate_vertices) for h in hist],
        },
        "synthesis_s": ss.design_s,
    }


def run_start(
    name, st, cfg, loss_cfg, plant, ref, mus, poly, hull, x_train, x_held, log, saturation=None
):
    """Design, refine and evaluate one start; returns its JSON record and the plotting data.
    ``saturation`` (a :class:`SaturationSetting`): every iterate also keeps the sector
    certificate of the δ-box (docs/saturation.md §9)."""
    res = C.build_on(name, mus).result.require()  # D.build; Table 1 built it in the main job
    Q0, Y0, keep = res.Q, res.Y, None
    if saturation is not None:
        sec, keep, Q0, Y0 = _saturation_start(name, res, poly, mus, saturation, log)
    extra = None if keep is None else keep.constraints()
    cset = projection.Projector(poly.vertices, Q0, Y0, margin=st.margin, samples=mus, extra=extra)
    log(
        f"[{name}] K0 = {np.array2string(res.K, precision=2)}; projecting onto the "
        f"{poly.name} LMIs ({poly.n_vertices} vertices), margin γ = {st.margin}"
    )
    t0 = time.perf_counter()
    objective = RF.Objective.one_step(plant, ref, loss_cfg)
    out = RF.refine((Q0, Y0), x_train, cset, objective=objective, cfg=cfg, keep=keep, log=log)
    rec = run_record(name, out, time.perf_counter() - t0)
    if keep is not None:
        rec["saturation_certificate"] = _saturation_record(
            sec, keep, out, saturation, poly, mus, log
        )
    plot = {}
    for key, K, Q in (("start", out.K0, Q0), ("tuned", out.K, out.Q)):
        cert = lmi.certify(K, hull.vertices, mus, Q=Q)
        outside = outside_check(K, hull.vertices)
        ev = evaluate(plant, ref, K, x_held, None, st.rho)
        ev_sat = evaluate(plant, ref, K, x_held, st.u_max, st.rho)
        low = lowest_saturation(plant, ref, K, x_held, st.rho)
        rec[key] = {
            "K": K,
            "Q": Q,
            "certificate_margin": float(cert.margin),
            "certified": bool(cert.certified),
            "outside_check": outside,
            "heldout": _heldout_record(ev, ev_sat, low, st.u_max),
        }
        plot[key] = (ev, ev_sat)
        h = rec[key]["heldout"]
        log(
            f"[{name}] {key}: margin {cert.margin:.2e} (outside check "
            f"{'passed' if outside['passed'] else 'FAILED'}), held-out peak mean "
            f"{h['peak_tau_mean']:.2f} Nm, max {h['peak_tau_max']:.2f} Nm, success "
            f"{h['success_rate']:.2f} (±{st.u_max:g} Nm: {h['saturated']['success_rate']:.2f})"
            f", lowest saturation {low}"
        )
    rec["history"] = history_record(out.history)
    return rec, plot


HISTORY_FIELDS = (
    "it",
    "loss",
    "peak_smooth",
    "peak_max",
    "peak_mean",
    "track",
    "failed",
    "K",
    "margin",
    "step_s",
    "project_s",
    "sdp",
    "sdp_s",
    "accepted",
)


def history_record(hist) -> dict:
    """The ``history`` of refine.json: field → one value per iterate (``StepInfo``)."""
    return {f: [getattr(h, f) for h in hist] for f in HISTORY_FIELDS}


def run_record(name: str, out: RF.RefineResult, refine_s: float) -> dict:
    """The timing and acceptance record of one :func:`jaxacro.refine.refine` run."""
    steps = out.history[:-1]
    sdp_times = [h.sdp_s for h in steps if h.sdp]
    return {
        "design": name,
        "refine_s": refine_s,
        "compile_s": out.compile_s,
        "projector_build_s": out.projector_build_s,
        "best_it": out.best_it,
        "step_s_mean": float(np.mean([h.step_s for h in steps[1:]])) if len(steps) > 1 else None,
        "project_s_mean": float(np.mean([h.project_s for h in steps])) if steps else None,
        "sdp_fraction": float(np.mean([h.sdp for h in steps])) if steps else None,
        "sdp_s_mean": float(np.mean(sdp_times)) if sdp_times else None,
        "rejected": int(sum(not h.accepted for h in steps)),
    }


def _plot_history(rec, path):
    h = rec["history"]
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
    ax[0].plot(h["it"], h["loss"], "k.-")
    ax[0].set_yscale("log")
    ax[0].set(xlabel="iteration", ylabel="training loss", title="loss")
    ax[1].plot(h["it"], h["peak_max"], ".-", label="max over batch")
    ax[1].plot(h["it"], h["peak_mean"], ".-", label="batch mean")
    ax[1].plot(h["it"], h["peak_smooth"], ":", label="smooth max (loss)")
    ax[1].axhline(10, color="r", lw=0.8, ls="--", label="±10 Nm")
    ax[1].set_yscale("log")
    ax[1].set(xlabel="iteration", ylabel="peak |τ2| [Nm]", title="training peak torque")
    ax[1].legend(fontsize=8)
    ax[2].plot(h["it"], h["margin"], "g.-")
    ax[2].set_yscale("log")
    ax[2].set(
        xlabel="iteration",
        ylabel="certificate margin [1/s]",
        title="certificate margin (every iterate)",
    )
    fig.suptitle(f"refinement from {rec['design']}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


N_TRACES = 4  # held-out cases shown in the traces figure


def _plot_traces(plot, deltas, path, u_max, n=N_TRACES):
    fig, axes = plt.subplots(2, n, figsize=(3.4 * n, 5.6), sharex=True)
    for j in range(n):
        for row, (sat, lab) in enumerate(((0, "unsaturated"), (1, f"±{u_max:g} Nm"))):
            ax = axes[row, j]
            for key, c in (("start", "C0"), ("tuned", "C3")):
                tr = plot[key][sat]["traj"]
                ax.plot(np.asarray(tr.t[j]), np.asarray(tr.tau[j]), c, label=key)
            ax.axhline(u_max, color="k", lw=0.6, ls="--")
            ax.axhline(-u_max, color="k", lw=0.6, ls="--")
            lim = max(
                3 * u_max,
                1.1
                * max(
                    float(np.max(np.abs(np.asarray(plot[k][sat]["traj"].tau[j]))))
                    for k in ("tuned",)
                ),
            )
            ax.set_ylim(-lim, lim)
            ax.set_title(f"δ = ({deltas[j, 0]:+.2f}, {deltas[j, 1]:+.2f}), {lab}", fontsize=8)
            if row == 1:
                ax.set_xlabel("t [s]")
            if j == 0:
                ax.set_ylabel("τ2 [Nm]")
                ax.legend(fontsize=8)
    fig.suptitle("hip torque, certified start vs tuned, same held-out initial errors")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_distributions(plot, path, u_max):
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    for a, sat, lab in ((ax[0], 0, "unsaturated"), (ax[1], 1, f"±{u_max:g} Nm")):
        allp = np.concatenate([plot[k][sat]["peak"] for k in ("start", "tuned")])
        bins = np.geomspace(max(allp.min(), 0.1), max(allp.max(), 1.0) * 1.01, 40)
        for key, c in (("start", "C0"), ("tuned", "C3")):
            p = plot[key][sat]["peak"]
            a.hist(
                p,
                bins=bins,
                alpha=0.55,
                color=c,
                label=f"{key}: mean {p.mean():.1f}, max {p.max():.1f} Nm",
            )
        a.axvline(u_max, color="k", ls="--", lw=0.8)
        a.set_xscale("log")
        a.set(xlabel="peak |τ2| on the held-out batch [Nm]", ylabel="cases", title=lab)
        a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fmt(v, f="{:.2f}"):
    return "—" if v is None else f.format(v)


def _table(records, u_max):
    lines = [
        "| start | gain | K | margin [1/s] | outside check | peak τ mean / median / max [Nm] "
        f"| success | failed | final error ratio | ±{u_max:g} Nm: success | lowest saturation "
        "[Nm] |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in records:
        for key in ("start", "tuned"):
            g = r[key]
            h = g["heldout"]
            s = h["saturated"]
            K = ", ".join(f"{k:.4g}" for k in np.asarray(g["K"]))
            oc = "passed" if g["outside_check"]["passed"] else "FAILED"
            lines.append(
                f"| {r['design']} | {key} | ({K}) | {g['certificate_margin']:.2e} | {oc} | "
                f"{h['peak_tau_mean']:.1f} / {h['peak_tau_median']:.1f} / "
                f"{h['peak_tau_max']:.3g} | {h['success_rate']:.3f} | {h['failure_rate']:.3f} | "
                f"{h['final_error_ratio_mean']:.3f} | {s['success_rate']:.3f} | "
                f"{_fmt(h['lowest_saturation'])} |"
            )
    lines += [
        "",
        "Lowest saturation: the smallest u_max at which every held-out case succeeds; "
        "— when no level works (some cases fail even unsaturated).",
    ]
    return "\n".join(lines)


def _saturation_md(records, ss: SaturationSetting) -> list:
    """refine.md's section on the saturation certificate kept by the refinement."""
    lines = [
        "",
        f"## Refinement that keeps the saturation certificate (±{ss.u_max:g} Nm)",
        "",
        "Every iterate's projection also enforces the sector conditions for the δ-box of radius "
        "R at the stated rate (docs/saturation.md §9), re-checked with numpy "
        "(`satcert.check`, `lmi.certify`). Radii: the largest δ-box certified for the gain "
        "(`satcert.certify_sector`; tuned: the larger of that and its own ellipsoid's). "
        f"Largest radius of any linear gain (`satcert.design`): {ss.largest_any_gain:.4f}.",
        "",
        "| start | R requested | R tuned at | start r | tuned r | every iterate certified |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in records:
        c = r["saturation_certificate"]
        lines.append(
            f"| {r['design']} | {c['region_requested']:g} | {c['region']:.4f}"
            f"{'' if c['feasible'] else ' (requested R infeasible)'} | "
            f"{c['start_radius']:.4f} | {c['tuned_radius']:.4f} | "
            f"{'yes' if c['certified_every_iterate'] else 'NO'} |"
        )
    return lines


def study(
    out: Path,
    plant,
    st: StudyConfig = STUDY,
    cfg: RF.RefineConfig = RF.RefineConfig(),
    loss_cfg: RF.LossConfig = RF.LossConfig(),
    quick: bool = False,
    log=print,
    saturation: tuple | None = None,
) -> dict:
    """Certified vs tuned for every start of ``st``; writes the outputs, returns refine.json.
    ``saturation`` = (U, R): every iterate keeps the sector certificate of the δ-box of radius R
    at ±U Nm (or the start's largest radius where R exceeds it; docs/saturation.md §9)."""
    out = Path(out)
    t_all = time.perf_counter()
    ref = C.reference(plant)  # R.pseudo_passive_step(plant), once per process
    _, mus = R.mu_samples(ref, 279)
    hull = polytopes.hull(mus)
    poly = D.polytope(st.polytope, mus)
    n_train, n_held = st.n_train, st.n_heldout
    d_train = RF.sample_deltas(n_train, st.seed, st.delta_bound)
    d_held = RF.sample_deltas(n_held, st.seed + 1, st.delta_bound)
    x_train = rollout.initial_state(ref, d_train)
    x_held = rollout.initial_state(ref, d_held)
    ss = None
    if saturation is not None:
        ss = saturation_setting(ref, mus, poly, *saturation, log)
    names = list(st.starts)  # the first is the main start
    records, plots = [], {}
    for name in names:
        rec, plot = run_start(
            name, st, cfg, loss_cfg, plant, ref, mus, poly, hull, x_train, x_held, log, ss
        )
        records.append(rec)
        plots[name] = plot
        tag = name.replace("-", "_")
        with cli.atomic(out / f"refine_history_{tag}.png") as tmp:
            _plot_history(rec, tmp)
        with cli.atomic(out / f"refine_traces_{tag}.png") as tmp:
            _plot_traces(plot, d_held, tmp, st.u_max)
        with cli.atomic(out / f"refine_peaks_{tag}.png") as tmp:
            _plot_distributions(plot, tmp, st.u_max)
    main_rec = records[0]
    wall = time.perf_counter() - t_all
    doc = {
        "main_start": main_rec["design"],
        "start": main_rec["start"],
        "tuned": main_rec["tuned"],
        "history": main_rec["history"],
        "starts": {r["design"]: r for r in records},
        "polytope": {"name": poly.name, "n_vertices": poly.n_vertices, "vertices": poly.vertices},
        "hull_vertices": hull.vertices,
        "settings": {
            "steps": cfg.steps,
            "lr": cfg.lr,
            "w_track": loss_cfg.w_track,
            "temp": loss_cfg.temp,
            "margin": st.margin,
            "u_max": st.u_max,
            "rho": st.rho,
            "train": n_train,
            "heldout": n_held,
            "seed_train": st.seed,
            "seed_heldout": st.seed + 1,
            "delta_bound": st.delta_bound,
            "n_steps": loss_cfg.n_steps,
            "quick": quick,
        },
        "success_criterion": (
            f"experiments.common: no failure flag and "
            f"max|x(T) - x_ref(T)| <= {st.rho} max|x(0) - x_ref(0)|; "
            "peak torque up to a failure; final_error_mean: mean of max|x(T) - x_ref(T)|; "
            "final_error_ratio_mean: mean of that over max|x(0) - x_ref(0)|; "
            "final_xi_error_mean: mean ||e(T)||/||e(0)|| (xi coords)"
        ),
        "wall_s": wall,
    }
    if ss is not None:
        doc["saturation_certificate"] = main_rec["saturation_certificate"]
    cli.write_json(out / "refine.json", doc)
    md = [
        "# Certified vs tuned gains (docs/method.md §9)\n",
        f"Projection onto the {poly.name} LMIs ({poly.n_vertices} vertices) with decay-rate "
        f"margin γ = {st.margin} 1/s; {cfg.steps} projected-Adam steps (lr {cfg.lr}) on "
        f"{n_train} training cases (seed {st.seed}); evaluation on {n_held} held-out cases "
        f"(seed {st.seed + 1}), δ ~ U[±0.2]². Success (docs/method.md §7): no failure "
        f"flag and ‖x(T) − x_ref(T)‖∞ ≤ {st.rho}·‖x(0) − x_ref(0)‖∞; final error: the mean "
        "of that ratio. Peak τ: max |τ2| up to a failure. Margin: "
        "`lmi.certify` on the hull vertices and the 279 μ(t) samples (every iterate "
        "certified); outside check: a plain CLARABEL search for P ⪰ I with "
        "(A_i+BK)ᵀP + P(A_i+BK) ⪯ −10⁻⁶ I on the hull vertices, eigenvalues rechecked. "
        "The mean peak torque is dominated by the few cases that fail (near s(q) = 0 the "
        "commanded torque reaches 10⁴ Nm before the flag trips); the median shows the bulk.\n",
        _table(records, st.u_max),
        "",
        "| start | step (grad + Adam) [s] | map back [s] | SDP needed | SDP solve [s] | "
        "rejected | compile [s] | total [s] |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in records:
        md.append(
            f"| {r['design']} | {_fmt(r['step_s_mean'], '{:.3f}')} | "
            f"{_fmt(r['project_s_mean'], '{:.3f}')} | {_fmt(r['sdp_fraction'])} | "
            f"{_fmt(r['sdp_s_mean'], '{:.3f}')} | {r['rejected']} | "
            f"{r['compile_s']:.1f} | {r['refine_s']:.1f} |"
        )
    for r in records:
        tag = r["design"].replace("-", "_")
        md += [
            "",
            f"## {r['design']}",
            "",
            f"![history](refine_history_{tag}.png)",
            "",
            f"![traces](refine_traces_{tag}.png)",
            "",
            f"![peaks](refine_peaks_{tag}.png)",
        ]
    if ss is not None:
        md += _saturation_md(records, ss)
    md += ["", f"Wall time {wall:.0f} s."]
    cli.write_text(out / "refine.md", "\n".join(md) + "\n")
    log(f"wrote {out / 'refine.json'} and {out / 'refine.md'} ({wall:.0f} s)")
    return doc

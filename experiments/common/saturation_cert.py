"""The study behind ``experiments.certify_saturation``: certified regions of initial errors under
the torque limit for every design, the saturation-aware syntheses, the plant check and the
δ-plane figures (docs/saturation.md)."""

from __future__ import annotations

import sys
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from experiments import common as C  # noqa: E402
from experiments.common import cli  # noqa: E402
from experiments.common import gait as GAIT  # noqa: E402
from jaxacro import designs as designs_  # noqa: E402
from jaxacro import lmi, polytopes  # noqa: E402
from jaxacro import montecarlo as mc  # noqa: E402
from jaxacro import reference as R  # noqa: E402
from jaxacro import rollout as ro  # noqa: E402
from jaxacro import satcert as S  # noqa: E402
from jaxacro.walking import certify as WC  # noqa: E402
from jaxacro.walking import gait as G  # noqa: E402
from jaxacro.walking import sweep as SW  # noqa: E402

SYNTH = {"sat-box": "box", "sat-hull": "hull"}
DESIGNS = designs_.PAPER_DESIGNS + tuple(SYNTH)
QUICK_DESIGNS = ("h2-prism", "sat-box")
# The sizes of the full study and of --quick (also what experiments.reproduce passes)
FULL = dict(designs=DESIGNS, n_check=256, n_mc=1024, cert_samples=279, first_order=True)
QUICK = dict(
    designs=QUICK_DESIGNS, n_check=32, n_mc=128, cert_samples=65, first_order=False, quick=True
)
# (JSON key, first-order model?): the contract's two certificates use the frozen model; the
# first-order ones (docs/saturation.md §2) are reported beside them
KINDS = (
    ("linear", False),
    ("sector", False),
    ("linear_first_order", True),
    ("sector_first_order", True),
)
N_DENSE = 2049  # μ(t) samples at which every decay certificate is re-checked
# Walking (docs/saturation.md §10): the default gait on the walk study's grid, its designs from
# 100 μ samples; the across-impact certificate on the hull of ``hull_samples`` samples, at the
# rates ``rates`` (None: max_common_rate × (0, .25, .5, .75, .95)); the walk check from
# ``n_check`` starts over ``steps`` steps; scales of E tried for the plant-validated region
WALK_FULL = dict(
    gait_n=256,
    hull_samples=100,
    rates=None,
    n_check=64,
    steps=30,
    n_per_step=128,
    scales=(1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125),
    lambdas=(0.5, 0.7, 0.9, 0.99),
    segments=32,
)
WALK_QUICK = dict(
    gait_n=256,
    hull_samples=65,
    rates=(0.0,),
    n_check=8,
    steps=20,
    n_per_step=128,
    scales=(),
    lambdas=(),
    segments=8,  # the scheduled SDP, the quick job's largest solve: 8 segments (full: 32)
)


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _ukey(u: float) -> str:
    return f"{u:g}"


def _cert_entry(cert: S.EllipsoidCertificate, c_tau, pc: S.PlantCheck | None) -> dict:
    model = "first_order" if cert.model == "first_order" else "frozen"
    d = {
        "P": cert.P,
        "rate": cert.rate,
        "radius": cert.radius,
        "status": cert.status,
        "certified": cert.certified,
        "w_limit": cert.w_limit,
        "P_delta": cert.P_delta,
        "n_vertices": cert.n_vertices,
        "solve_s": cert.solve_s,
    }
    d["model"] = model
    if cert.kind == "sector":
        d["G"], d["T"] = cert.G, cert.T
    if cert.message:
        d["message"] = cert.message
    if cert.check is not None:
        d["check"] = cert.check._asdict()
    if cert.certified:
        d["neglected_torque"] = S.neglected_torque(cert.P, c_tau)
    if pc is not None:
        d["plant_check"] = _pc_entry(pc)
    return d


def _pc_entry(pc: S.PlantCheck) -> dict:
    return {
        "n": pc.n,
        "success_rate": pc.success_rate,
        "reasons": pc.reasons,
        "stayed_in_E": float(np.mean(pc.stayed)),
        "decayed": float(np.mean(pc.decayed)),
        "saturated": float(np.mean(pc.saturated)),
        "flagged": float(np.mean(pc.failed)),
        "worst_error_ratio": float(np.max(pc.final_error / pc.initial_error)),
        "success_rate_unsaturated": (
            None if pc.success_unsaturated is None else float(np.mean(pc.success_unsaturated))
        ),
    }


def study(
    params,
    designs=DESIGNS,
    u_max=(C.PAPER_UMAX,),
    design_u_max: float = C.PAPER_UMAX,
    rate: float = S.DEFAULT_RATE,
    polytope: str = "hull",
    cert_samples: int = 279,
    n_check: int = 256,
    n_mc: int = 1024,
    seed: int = 0,
    quick: bool = False,
    first_order: bool = True,
) -> tuple[dict, dict]:
    """The certificates, syntheses, plant checks and Monte-Carlo maps of every design and
    torque limit (docs/saturation.md); returns (JSON-able record, figure data per design).
    ``first_order``: also the certificates of the first-order saturation model."""
    t0 = time.perf_counter()
    _log("reference step, μ(t), polytopes")
    ref = C.reference(params)
    _, mu = R.mu_samples(ref, 279)
    _, mu_dense = R.mu_samples(ref, N_DENSE)
    polys = {k: getattr(polytopes, k)(mu) for k in ("box", "prism", "hull")}
    # the certificates' polytope; its hull may come from fewer samples (--cert-samples): the
    # decay is re-checked at N_DENSE samples of μ(t) in any case
    _, mu_c = R.mu_samples(ref, cert_samples)
    V = getattr(polytopes, polytope)(mu_c).vertices
    J = S.initial_error_map(ref)
    c_tau = S.torque_sensitivity(ref)
    sats = {u: S.saturation_model(ref, u) for u in u_max}
    sats_fo = {u: S.saturation_model(ref, u, "first_order") for u in u_max} if first_order else {}
    kinds = [(k, fo) for k, fo in KINDS if first_order or not fo]
    sat_design = S.saturation_model(ref, design_u_max)
    _log("gains")
    gains = designs_.gains([n for n in designs if n not in SYNTH], ref)
    entries, figs = {}, {}
    for name in designs:
        entry: dict = {}
        if name in SYNTH:
            _log(f"{name}: saturation-aware synthesis on the {SYNTH[name]} at ±{design_u_max:g}")
            res = S.design(polys[SYNTH[name]].vertices, J, sat_design, rate, "sector")
            entry["designed_for"] = {
                "u_max": design_u_max,
                "polytope": SYNTH[name],
                "rate": rate,
                "kind": "sector",
                "radius": res.radius,
                "status": res.status,
            }
            if not res.certified:
                entries[name] = {"K": None, "by_u_max": {}, **entry, "message": res.message}
                _log(f"  {name}: no design ({res.status}: {res.message})")
                continue
            K = res.K
        else:
            K = gains[name]
        entry = {"K": K, "norm": float(np.linalg.norm(K)), **entry, "by_u_max": {}}
        fig_rows = []
        for u, sat in sats.items():
            certs, pcs = {}, {}
            for kind, model in kinds:
                fn = S.certify_linear if kind.startswith("linear") else S.certify_sector
                cert = fn(K, V, J, (sats_fo if model else sats)[u], rate, samples=mu_dense)
                pc = None
                if cert.certified:
                    pc = S.plant_check(params, ref, cert, n_check, seed)
                certs[kind], pcs[kind] = cert, pc
                msg = (
                    f"radius {cert.radius:.4g}, plant {100 * pc.success_rate:.1f}% of {pc.n}"
                    if pc is not None
                    else f"{cert.status} {cert.message}"
                )
                _log(f"  {name} ±{u:g} Nm {kind}: {msg} ({cert.solve_s:.1f} s)")
            done = [pcs[k] for k in ("linear", "sector") if pcs[k] is not None]
            n_all = sum(p.n for p in done)
            ok_all = sum(int(np.sum(p.success)) for p in done)
            sample = mc.draw(n_mc, seed, 0.2)
            o = mc.evaluate(params, ref, K, sample, u_max=u, cfg=ro.MONTE_CARLO, chunk=n_check)
            _log(f"  {name} ±{u:g} Nm Monte-Carlo ±20%: {100 * np.mean(o.success):.1f}%")
            entry["by_u_max"][_ukey(u)] = {
                **{k: _cert_entry(certs[k], c_tau, pcs[k]) for k, _ in kinds},
                "plant_check": {
                    "n": n_all,
                    "success_rate": ok_all / n_all if n_all else None,
                    "of": [k for k in ("linear", "sector") if pcs[k] is not None],
                },
                "montecarlo": {
                    "n": sample.n,
                    "dq_span": 0.2,
                    "success_rate": float(np.mean(o.success)),
                },
            }
            fig_rows.append((u, certs, pcs, sample.delta_dq, o.success))
        entries[name] = entry
        figs[name] = fig_rows
    record = {
        "J": J,
        "designs": entries,
        "saturation_model": {
            _ukey(u): {
                "u_max": u,
                "w_limit": s.w_limit,
                "t_worst": s.t_worst,
                "alpha_ref_range": [float(s.alpha_ref.min()), float(s.alpha_ref.max())],
                "tau_ref_max": float(np.max(np.abs(s.tau_ref))),
            }
            for u, s in sats.items()
        },
        "config": {
            "u_max": list(u_max),
            "design_u_max": design_u_max,
            "rate": rate,
            "polytope": polytope,
            "n_vertices": int(V.shape[0]),
            "cert_samples": cert_samples,
            "vertices": V,
            "n_dense_samples": N_DENSE,
            "n_check": n_check,
            "n_mc": n_mc,
            "seed": seed,
            "quick": quick,
            "first_order": first_order,
            "n_steps": ro.MONTE_CARLO.n_steps,
            "params": params.to_dict(),
            "solver": {"name": "CLARABEL", **lmi.CLARABEL_OPTS},
        },
        "criterion": (
            "no flag (singular, nonfinite, fell) and ‖x(T) − x_ref(T)‖∞ ≤ "
            f"{ro.RHO:g}·‖x(0) − x_ref(0)‖∞ + {mc.DEFAULT_TOL:g}"
        ),
        "convention": "V = e^T P e, e = xi - xi_ref; u = K e; e(0) = J delta",
    }
    record["wall_s"] = time.perf_counter() - t0
    return record, figs


def _ellipse(Pd, n=200):
    th = np.linspace(0, 2 * np.pi, n)
    L = np.linalg.cholesky(Pd)
    return np.linalg.solve(L.T, np.stack([np.cos(th), np.sin(th)]))


def _draw_region(ax, certs):
    for kind, ls in (("linear", "--"), ("sector", "-")):
        c = certs[kind]
        if not c.certified:
            continue
        xy = _ellipse(c.P_delta)
        ax.plot(xy[0], xy[1], "k", ls=ls, lw=1.4, label=f"E ({kind}), r = {c.radius:.3g}")
        r = c.radius
        ax.plot([-r, r, r, -r, -r], [-r, -r, r, r, -r], color="tab:blue", ls=ls, lw=1.0)


def figure(name, rows, path) -> None:
    fig, axes = plt.subplots(
        len(rows), 2, figsize=(11, 5 * len(rows)), squeeze=False, constrained_layout=True
    )
    for i, (u, certs, pcs, d_mc, s_mc) in enumerate(rows):
        ax = axes[i, 0]
        ax.scatter(*d_mc[s_mc].T, s=6, c="tab:green", label="success")
        ax.scatter(*d_mc[~s_mc].T, s=6, c="tab:red", label="failure")
        _draw_region(ax, certs)
        ax.set(
            xlim=(-0.21, 0.21),
            ylim=(-0.21, 0.21),
            xlabel="δ1",
            ylabel="δ2",
            title=f"{name}, ±{u:g} Nm: Monte-Carlo over ±20% ({100 * s_mc.mean():.0f}% succeed)",
        )
        ax.set_aspect("equal")
        ax.legend(fontsize=7, loc="upper right")
        ax = axes[i, 1]
        lim = np.zeros(2)
        for kind, m in (("linear", "s"), ("sector", "o")):
            pc = pcs[kind]
            if pc is None:
                continue
            ok = pc.success
            ax.scatter(*pc.delta[ok].T, s=10, marker=m, c="tab:green", label=f"{kind}: success")
            ax.scatter(*pc.delta[~ok].T, s=14, marker=m, c="tab:red", label=f"{kind}: failure")
            lim = np.maximum(lim, np.max(np.abs(pc.delta), axis=0))
        _draw_region(ax, certs)
        if lim.max() > 0:
            ax.set(xlim=(-1.15 * lim[0], 1.15 * lim[0]), ylim=(-1.15 * lim[1], 1.15 * lim[1]))
        ax.set(
            xlabel="δ1",
            ylabel="δ2",
            title="plant check inside the certified regions (axes not to scale)",
        )
        ax.legend(fontsize=7, loc="upper right")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def fo_radii(b: dict) -> str:
    if "linear_first_order" not in b:
        return "—"
    return f"{b['linear_first_order']['radius']:.4g}, {b['sector_first_order']['radius']:.4g}"


def markdown(record: dict, fig_names: dict) -> str:
    c = record["config"]
    lines = [
        "# Certified regions of initial errors under the torque limit",
        "",
        "Model and certificates: docs/saturation.md. Certificates on the "
        f"{c['polytope']} ({c['n_vertices']} vertices; decay re-checked at "
        f"{c['n_dense_samples']} samples of μ(t)), stated decay rate {c['rate']:g} /s "
        "(V̇ ≤ −rate·V on E). radius r: the whole box |δ|∞ ≤ r of relative velocity errors "
        "lies in E. Plant check: the nonlinear saturated Acrobot from the box corners and "
        f"{c['n_check'] - 4} points of each certified δ-ellipse (a quarter on its boundary); "
        f"success = {record['criterion']}.",
        "",
        "J (e(0) = J δ): "
        + "; ".join(
            "(" + ", ".join(f"{v:.6g}" for v in row) + ")" for row in np.asarray(record["J"])
        ),
        "",
    ]
    for uk, sm in record["saturation_model"].items():
        lines += [
            f"## ±{uk} Nm",
            "",
            f"ū = min_t |α_ref|(u_max − |τ_ref|) = {sm['w_limit']:.6g} (at t = "
            f"{sm['t_worst']:.4f} s; α_ref ∈ [{sm['alpha_ref_range'][0]:.4g}, "
            f"{sm['alpha_ref_range'][1]:.4g}], max|τ_ref| = {sm['tau_ref_max']:.4g} Nm).",
            "",
            "| design | ‖K‖ | r linear | r sector | plant: linear | plant: sector "
            "| failures (flag / left E / slow) | V non-increasing | same points unsaturated "
            "| neglected τ on E [Nm] | r linear, sector (first-order model) "
            "| plant (first-order) | Monte-Carlo ±20% |",
            "|---|---:|---:|---:|---:|---:|---|---:|---:|---:|---|---|---:|",
        ]
        for name, d in record["designs"].items():
            if uk not in d["by_u_max"]:
                lines.append(f"| {name} | — | no design | | | | | | | | | | |")
                continue
            b = d["by_u_max"][uk]

            def pcs(kind, b=b):
                if kind not in b:
                    return "—"
                p = b[kind].get("plant_check")
                return "—" if p is None else f"{100 * p['success_rate']:.1f}% of {p['n']}"

            fails, stay, negl, uns = [], [], [], []
            for kind in ("linear", "sector"):
                p = b[kind].get("plant_check")
                if p is not None:
                    r = p["reasons"]
                    fails.append(f"{r['flag']}/{r['left_E']}/{r['slow']}")
                    stay.append(f"{100 * p['stayed_in_E']:.0f}%")
                    su = p["success_rate_unsaturated"]
                    uns.append("—" if su is None else f"{100 * su:.1f}%")
                    negl.append(f"{b[kind]['neglected_torque']:.3g}")
            lines.append(
                f"| {name} | {d['norm']:.4g} | {b['linear']['radius']:.4g} | "
                f"{b['sector']['radius']:.4g} | {pcs('linear')} | {pcs('sector')} | "
                f"{', '.join(fails) or '—'} | {', '.join(stay) or '—'} | "
                f"{', '.join(uns) or '—'} | {', '.join(negl) or '—'} | "
                f"{fo_radii(b)} | {pcs('linear_first_order')}, {pcs('sector_first_order')} | "
                f"{100 * b['montecarlo']['success_rate']:.1f}% |"
            )
        lines.append("")
    syn = {k: v for k, v in record["designs"].items() if "designed_for" in v}
    if syn:
        lines += ["## Saturation-aware syntheses", ""]
        for name, d in syn.items():
            f = d["designed_for"]
            k = "—" if d["K"] is None else "(" + ", ".join(f"{v:.6g}" for v in d["K"]) + ")"
            lines.append(
                f"- {name}: sector design on the {f['polytope']} at ±{f['u_max']:g} Nm, rate "
                f"{f['rate']:g} /s: K = {k}, radius on its own polytope {f['radius']:.4g} "
                f"({f['status']})."
            )
        lines.append("")
    lines += [
        "Failure reasons: *flag* — the rollout left the regular region; *left E* — V(e(t)) "
        "rose above V(e(0)) (the first-order model fails along that trajectory); *slow* — V "
        "did not increase (as certified) but ‖x(T) − x_ref(T)‖∞ > ‖x(0) − x_ref(0)‖∞: the "
        "certificate bounds V = eᵀPe, not the state error's ∞-norm after one step. "
        "*neglected τ on E*: max over t and E of |∂τ_pp/∂e · e|, the first-order change of the "
        "pseudo-passive torque −β/α that the model (α, β frozen at the reference) leaves out "
        "(linear, sector). *first-order model*: the same certificates with that change "
        "included, the dead-zone acting on (K + α_ref c(t)) e (JSON keys linear_first_order, "
        "sector_first_order).",
        "",
    ]
    for name, fn in fig_names.items():
        lines += [f"### {name}", "", f"![{name}]({fn})", ""]
    lines.append(f"Wall time {record['wall_s']:.0f} s.")
    return "\n".join(lines) + "\n"


def write(out, params, walking: bool = True, step_min=None, **kw) -> tuple[dict, str]:
    """Run :func:`study` and write DIR/saturation_cert.json, .md and one figure per design; with
    ``walking`` also :func:`walking_study` (the ``walking`` key, its table and figure; the
    walks with the guard's step_min [m], None: the gait's default)."""
    out = cli.out_dir(out)
    record, figs = study(params, **kw)
    wmd = ""
    if walking:
        rec_w, wrows = walking_study(
            kw.get("quick", False), kw.get("design_u_max", C.PAPER_UMAX), step_min=step_min
        )
        record["walking"] = rec_w
        with cli.atomic(out / "saturation_cert_walking.png") as tmp:
            walking_figure(wrows, tmp)
        wmd = "\n" + walking_markdown(rec_w, "saturation_cert_walking.png")
    names = {}
    for name, rows in figs.items():
        fn = f"saturation_cert_{name}.png"
        with cli.atomic(out / fn) as tmp:
            figure(name, rows, tmp)
        names[name] = fn
    cli.write_json(out / "saturation_cert.json", record)
    md = markdown(record, names) + wmd
    cli.write_text(out / "saturation_cert.md", md)
    return record, md


# ----------------------------------------------------------------------------------------------
# Walking: certified errors across the impact (docs/saturation.md §10)


def _walk_pc(wc: WC.WalkCheck) -> dict:
    return {
        "n": wc.n,
        "success_rate": wc.success_rate,
        "steps": wc.steps,
        "reasons": wc.reasons,
        "flagged": float(np.mean(wc.flagged)),
        "saturated": float(np.mean(wc.saturated)),
        "stayed_in_E": float(np.mean(wc.v_max <= 1 + 1e-6)),
        "contraction_median": float(np.median(wc.contraction)),
        "contraction_max": float(np.max(wc.contraction)),
        "error_ratio_median": float(np.median(wc.error_ratio)),
    }


def _walk_check(g, K, P, radius, u_max, sz, seed, step_min) -> WC.WalkCheck:
    """``walking.certify.walk_check`` with the study's sizes sz (n_check, steps, n_per_step)."""
    n, steps, nps = sz["n_check"], sz["steps"], sz["n_per_step"]
    return WC.walk_check(g, K, P, radius, u_max, n, seed, steps, nps, step_min=step_min)


def _validated(g, K, P, radius, u_max, sz, seed, step_min=None):
    """The largest of the scales s (descending) at which every walk from s·E converges."""
    for s in sz["scales"]:
        wc = _walk_check(g, K, P / s**2, s * radius, u_max, sz, seed, step_min)
        if wc.success_rate == 1.0:
            return {"scale": s, "radius": s * radius, "n": wc.n, "steps": wc.steps}
    return {"scale": 0.0, "radius": 0.0, "n": sz["n_check"], "steps": sz["steps"]}


def _scheduled_entry(c: WC.ScheduledCertificate) -> dict:
    return {
        "feasible": c.certified,
        "status": c.status,
        "P": c.P,
        "radius": c.radius,
        "P_delta": c.P_delta,
        "step_factor": c.step_factor,
        "decay_max_eig": c.decay,
        "inclusion": c.inclusion,
        "impact": c.impact,
        "segments": c.segments,
        "solve_s": c.solve_s,
        "message": c.message,
    }


def _across_entry(ai: WC.AcrossImpact) -> dict:
    return {
        "feasible": ai.feasible,
        "status": ai.status,
        "kind": ai.kind,
        "P": ai.P,
        "rate": ai.rate,
        "radius": ai.radius,
        "P_delta": ai.P_delta,
        "impact_growth": ai.impact_growth,
        "step_factor": ai.step_factor,
        "best_step_factor": ai.best_step_factor,
        "best_rate": ai.best_rate,
        "max_rate": ai.max_rate,
        "rates": list(ai.rates),
        "message": ai.message,
    }


def _step_entry(sm: WC.StepMapCertificate) -> dict:
    d = {
        "status": sm.status,
        "certified": sm.certified,
        "P": sm.P,
        "lambda": sm.lam,
        "radius": sm.radius,
        "rho": sm.rho,
        "P_delta": sm.P_delta,
        "n_rows": sm.n_rows,
        "solve_s": sm.solve_s,
    }
    if sm.check is not None:
        d["lambda_achieved"] = sm.check.lam
        d["check"] = sm.check._asdict()
    if sm.message:
        d["message"] = sm.message
    return d


def walking_study(
    quick: bool = False, u_max: float = C.PAPER_UMAX, seed: int = 0, progress=None, step_min=None
):
    """The walking certificates of every paper design on the default gait at ±u_max
    (docs/saturation.md §10), the walks with the guard's step_min [m] (None: the gait's
    default, docs/walking.md §3); returns (the ``walking`` record, figure rows)."""
    progress = progress or _log
    t0 = time.perf_counter()
    sz = WALK_QUICK if quick else WALK_FULL
    progress(f"walking: default gait (RK4 grid {sz['gait_n']}), designs, Ξ, ū(t) at ±{u_max:g}")
    tm = {k: 0.0 for k in ("gait", "model", "step_map", "across_impact", "scheduled", "walks")}
    g = C.solved_gait(n_steps=sz["gait_n"])  # G.solve_gait, once per process
    tm["gait"] = time.perf_counter() - t0
    _, mu = G.mu_samples(g, 100)
    built = GAIT.build_designs(mu)
    _, mu_h = G.mu_samples(g, sz["hull_samples"])
    V = polytopes.hull(mu_h).vertices
    wm = WC.walking_model(g, u_max)
    tm["model"] = time.perf_counter() - t0 - tm["gait"]
    designs, figs = {}, []
    for name, b in built.items():
        if isinstance(b, str):
            designs[name] = {"K": None, "status": "no_polytope", "message": b}
            progress(f"  walking {name}: no_polytope")
            continue
        if not b.result.ok:
            designs[name] = {"K": None, "status": str(b.result.status), "message": b.result.message}
            continue
        K = np.asarray(b.K, dtype=float)
        t1 = time.perf_counter()
        sm = WC.certify_step_map(g, K, wm)
        lam_radii = {f"{v:g}": WC.certify_step_map(g, K, wm, v).radius for v in sz["lambdas"]}
        t2 = time.perf_counter()
        ai = WC.certify_across_impact(K, V, wm, rates=sz["rates"], samples=mu_h)
        t3 = time.perf_counter()
        sc = WC.certify_scheduled(g, K, wm, sz["segments"])
        t4 = time.perf_counter()
        tm["step_map"] += t2 - t1
        tm["across_impact"] += t3 - t2
        tm["scheduled"] += t4 - t3
        entry = {
            "K": K,
            "status": str(b.result.status),
            "rho": sm.rho,
            "M": sm.M,
            "impact_lambda": ai.impact_growth,
            "across_impact": _across_entry(ai),
            "across_impact_scheduled": _scheduled_entry(sc),
            "step_map": _step_entry(sm),
        }
        entry["step_map"]["radius_by_lambda"] = lam_radii
        checks, wcs = [], {}
        certs = (("step_map", sm), ("across_impact", ai), ("across_impact_scheduled", sc))
        for key, c in certs:
            if not c.certified:
                continue
            P0 = c.P[0] if key == "across_impact_scheduled" else c.P
            wc = _walk_check(g, K, P0, c.radius, u_max, sz, seed, step_min)
            entry[key]["plant_check"] = _walk_pc(wc)
            checks.append((key, wc))
            wcs[key] = wc
        if sm.certified and sz["scales"]:
            entry["step_map"]["plant_validated"] = _validated(
                g, K, sm.P, sm.radius, u_max, sz, seed, step_min
            )
        tm["walks"] += time.perf_counter() - t4
        n_all = sum(w.n for _, w in checks)
        ok_all = sum(int(np.sum(w.success)) for _, w in checks)
        entry["plant_check"] = {
            "n": n_all,
            "success_rate": ok_all / n_all if n_all else None,
            "of": [k for k, _ in checks],
        }
        designs[name] = entry
        figs.append((name, sm, ai, sc, wcs, entry["step_map"].get("plant_validated")))
        pv = entry["step_map"].get("plant_validated", {})
        progress(
            f"  walking {name}: ρ(M) = {sm.rho:.4f}; step map {sm.status} r = {sm.radius:.4g}"
            f" (plant {100 * (wcs['step_map'].success_rate if 'step_map' in wcs else 0):.0f}%"
            f", all walk within r = {pv.get('radius', float('nan')):.3g}); across impact "
            f"{ai.status}, least V factor per step {ai.best_step_factor:.4g}; scheduled "
            f"{sc.status} r = {sc.radius:.4g}"
        )
    record = {
        "gait": {"a": g.a, "T": g.T, "n_steps": sz["gait_n"]},
        "u_max": u_max,
        "J": wm.J,
        "Xi": wm.Xi,
        "Xi_eigenvalues_abs": np.sort(np.abs(np.linalg.eigvals(wm.Xi)))[::-1],
        "w_limit_range": [float(wm.limits.min()), float(wm.limits.max())],
        "polytope": {"kind": "hull", "n_samples": sz["hull_samples"], "n_vertices": V.shape[0]},
        "step_lambda": WC.STEP_LAMBDA,
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in sz.items()},
        "criterion": (
            f"all {sz['steps']} steps completed, no flag, and ||x_plus_N - x_ref(0)||_2 <= "
            f"{SW.WALK_TOL:g} * ||x_plus_0 - x_ref(0)||_2"
        ),
        "convention": (
            "e = xi - xi_ref at the start of a step, V = e^T P e, E = {V <= 1}; e(0) = J delta; "
            "e+ = Xi e(T); M = Xi Phi(T, 0); impact_lambda = impact_growth = "
            "lambda_max(Xi^T P Xi, P) (V factor of the impact); step_map.lambda: the stated "
            "contraction of sqrt(V) per step"
        ),
        "designs": designs,
        "quick": bool(quick),
        "timings_s": tm,
    }
    record["wall_s"] = time.perf_counter() - t0
    return record, figs


def walking_figure(rows, path) -> None:
    """δ-plane per design: the walk-check starts (green: walks, red: not), the step-map ellipse
    and box, and the plant-validated ellipse."""
    fig, axes = plt.subplots(
        1,
        max(1, len(rows)),
        figsize=(5 * max(1, len(rows)), 5),
        squeeze=False,
        constrained_layout=True,
    )
    for ax, (name, sm, ai, sc, wcs, pv) in zip(axes[0], rows, strict=False):
        wc = wcs.get("step_map")
        if wc is not None:
            ax.scatter(*wc.delta[wc.success].T, s=10, c="tab:green", label="walks")
            ax.scatter(*wc.delta[~wc.success].T, s=14, c="tab:red", label="does not")
        if sm.certified:
            xy = _ellipse(sm.P_delta)
            ax.plot(xy[0], xy[1], "k-", lw=1.4, label=f"E step map, r = {sm.radius:.3g}")
            r = sm.radius
            ax.plot([-r, r, r, -r, -r], [-r, -r, r, r, -r], color="tab:blue", lw=1.0)
            if pv and pv["scale"] > 0:
                xy = _ellipse(sm.P_delta / pv["scale"] ** 2)
                ax.plot(xy[0], xy[1], "k--", lw=1.2, label=f"all walk, r = {pv['radius']:.3g}")
        for c, col, lab in ((ai, "m", "E across impact"), (sc, "tab:orange", "E(0) scheduled")):
            if c.certified:
                xy = _ellipse(c.P_delta)
                ax.plot(xy[0], xy[1], "-", color=col, lw=1.2, label=f"{lab}, r = {c.radius:.3g}")
        ax.set(xlabel="δ1", ylabel="δ2", title=f"{name}: walking, ±10 Nm (axes not to scale)")
        ax.legend(fontsize=7, loc="upper right")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def walking_markdown(w: dict, fig: str | None) -> str:
    """The walking section of saturation_cert.md."""
    lines = [
        f"## Walking: certified errors across the impact (±{w['u_max']:g} Nm)",
        "",
        f"Default gait (a = {w['gait']['a']:g}, T = {w['gait']['T']:g} s, RK4 grid "
        f"{w['gait']['n_steps']}); ū(t) ∈ [{w['w_limit_range'][0]:.4g}, "
        f"{w['w_limit_range'][1]:.4g}]; |eig Ξ| = "
        + ", ".join(f"{v:.3g}" for v in np.asarray(w["Xi_eigenvalues_abs"]))
        + f". Across-impact certificate: sector, on the hull of {w['polytope']['n_samples']} "
        f"μ samples ({w['polytope']['n_vertices']} vertices). Step map: λ = {w['step_lambda']:g}, "
        "torque rows at every node of the step. Walk check: the saturated walker from the box "
        "corners and points of the certified δ-ellipse (a quarter on its boundary); success = "
        f"{w['criterion']}. docs/saturation.md §10.",
        "",
        "| design | ρ(M) | across impact | least V factor per step (rate) | impact growth "
        "| scheduled across impact: r (V factor per step) | walks from E(0) "
        "| step map r (λ achieved) | r at λ = "
        + ", ".join(f"{v:g}" for v in w["config"]["lambdas"])
        + " | walks from the step-map E | failures | all walk within r |",
        "|---|---:|---|---:|---:|---:|---:|---:|---|---:|---|---:|",
    ]
    for name, d in w["designs"].items():
        if d["K"] is None:
            lines.append(f"| {name} | — | {d['status']} | | | | | | | | | |")
            continue
        ai, sm, sc = d["across_impact"], d["step_map"], d["across_impact_scheduled"]
        pc = sm.get("plant_check")
        ps = sc.get("plant_check")
        pv = sm.get("plant_validated", {})
        lam_a = sm.get("lambda_achieved")
        lines.append(
            f"| {name} | {d['rho']:.4f} | {ai['status']} (r = {ai['radius']:.3g}) | "
            f"{ai['best_step_factor']:.4g} ({ai['best_rate']:.3g}/s) | "
            f"{ai['impact_growth']:.4g} | {sc['status']} r = {sc['radius']:.4g} "
            f"({sc['step_factor']:.3g}) | "
            + ("—" if ps is None else f"{100 * ps['success_rate']:.1f}% of {ps['n']}")
            + f" | {sm['radius']:.4g} "
            f"({'—' if lam_a is None else f'{lam_a:.3f}'}) | "
            + ", ".join(f"{v:.3g}" for v in sm["radius_by_lambda"].values())
            + " | "
            + ("—" if pc is None else f"{100 * pc['success_rate']:.1f}% of {pc['n']}")
            + " | "
            + ("—" if pc is None else ", ".join(f"{k} {v}" for k, v in pc["reasons"].items()))
            + " | "
            + ("—" if not pv else f"{pv['radius']:.3g}")
            + " |"
        )
    lines += [
        "",
        "*across impact*: one ellipsoid on which V decays in the step at the stated rate "
        "(sector condition) and that the impact maps into itself, Ξ Q Ξᵀ ⪯ exp(rate·T) Q; "
        "*least V factor per step*: min over P (and the rates tried) of λmax(ΞᵀPΞ, P)·"
        "exp(−rate·T) for the unsaturated in-step decay — above 1 means no such ellipsoid exists. "
        "*scheduled across impact*: E(t) = {eᵀP(t)e ≤ 1} with P piecewise linear on the step's "
        "clock (decay at the μ-box vertices of each segment, the torque unsaturated, "
        "ΞᵀP(0)Ξ ⪯ P(T)); V factor per step = λmax(MᵀP(0)M, P(0)). "
        "*step map*: Q ≻ 0 with M Q Mᵀ ⪯ λ²Q and the torque unsaturated (first order) on "
        "Φ(t_k, 0)E at every node — first order in e. *all walk within r*: the largest scale "
        "of the step-map E (of those tried, config.scales) from which every simulated start "
        "walks: an empirical, not a certified, radius.",
        "",
    ]
    if fig:
        lines += [f"![walking]({fig})", ""]
    lines.append(f"Walking wall time {w['wall_s']:.0f} s.")
    return "\n".join(lines) + "\n"

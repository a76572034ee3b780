"""The main job: the paper's results and the project's headline, in one command.

    python -m experiments.reproduce [--quick] [--params FILE] --out results

Runs, in order, with progress, the same library and ``experiments.common`` functions as the
single scripts: the reference step (as experiments.reference), Table 1 and the μ polytope
figures (experiments.table1), the simulations of every design with and without ±10 Nm
saturation (experiments.simulate), the lowest workable saturation levels
(experiments.saturation), Fig. 2 and the Fig. 15 animation (experiments.figures), the
Monte-Carlo sweep (experiments.montecarlo), certified vs tuned gains (experiments.refine), the
certificates under the torque limit (experiments.certify_saturation), the walker's periodic
gait with its Poincaré stability (experiments.gait), walking over many steps
(experiments.walk) and the refinement with the walking objective (experiments.refine
--objective walking, refine.json key ``walking``), the walking robustness scorecard
(experiments.robustness) and the certificates the walker honours (experiments.certify_walking:
proof attempt, probabilistic certificate, falsification, empirical radius); then writes
DIR/README.md summarising every table with links to every figure. Without --quick every study
runs at its published size. --quick (for CI) uses 2048 RK4 steps (instead of 4096) for the
simulations and the saturation study, a coarser saturation grid, a shorter animation, a 64-case
Monte-Carlo sweep (QUICK_MC), a short refinement of the H2-sampling gain only (QUICK_REFINE;
walking: ``experiments.common.refine.WALK_STUDY_QUICK``), and the quick presets of the torque-limit
certificates, the gait, the walk, the scorecard and the walking certificates.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from experiments import common as C
from experiments.common import certify_walking as CW
from experiments.common import cli
from experiments.common import gait as GAIT
from experiments.common import montecarlo as MC
from experiments.common import reference_step as REF
from experiments.common import refine as RFS
from experiments.common import refine_walking as RFW
from experiments.common import robustness as ROB
from experiments.common import saturation as SAT
from experiments.common import saturation_cert as SC
from experiments.common import table1 as T1
from experiments.common import tracking as TR
from experiments.common import walk as WALK
from jaxacro import refine as RF

QUICK_REFINE = RFS.STUDY_QUICK._replace(n_train=8, n_heldout=32, steps=5)
QUICK_N_STEPS = 2048  # RK4 steps of the quick simulations and saturation study (published: 4096)
QUICK_MC = dict(n=64, n_steps=1024, chunk=64)  # the published sweep: n=2048, 2048 steps


_START = [time.perf_counter()]  # the job's clock, restarted by main


def _step(title: str, i: int, n: int):
    print(f"[{i}/{n}] {title} ... (at {time.perf_counter() - _START[0]:.0f} s)", flush=True)
    return time.perf_counter()


def _done(t0: float, timings: dict, key: str):
    dt = time.perf_counter() - t0
    timings[key] = dt
    print(f"      {key} done in {dt:.1f} s", flush=True)


def _stage_table(timings: dict, total: float) -> list[str]:
    """The wall time of every stage as a markdown table (the same numbers as run.json)."""
    rows = [f"| {k} | {v:.1f} |" for k, v in timings.items()]
    return ["| stage | wall time [s] |", "|---|---:|", *rows, f"| **total** | {total:.1f} |"]


def _fmt_flags(flags: dict) -> str:
    return ", ".join(k for k, v in flags.items() if v and k != "failed") or "–"


def _links(out: Path, names) -> str:
    """Links to those of ``names`` that this run produced (never to an older run's files)."""
    mine = set(cli.produced(out))
    return " · ".join(f"[{n}]({n})" for n in names if n in mine)


def _ours(path: Path) -> bool:
    return path.name in cli.produced(path.parent)


SWING_DELTA = C.SWING_DELTA


def _demote(md: str) -> str:
    """The headings of an included report, demoted below this README's sections."""
    return "\n".join("###" + ln.lstrip("#") if ln.startswith("#") else ln for ln in md.splitlines())


def _demoted(path: Path, title: str) -> list[str]:
    """Lines '## title', then the report at path with demoted headings (figure links dropped:
    they are listed at the end)."""
    md = path.read_text().strip() if _ours(path) else f"({path.name} missing)"
    lines = [ln for ln in md.splitlines() if not ln.startswith("![")]
    if lines and lines[0].startswith("#"):  # its title: replaced by this section's
        lines = lines[1:]
    # a heading left with nothing under it (its figures were dropped) goes too
    keep = []
    for i, ln in enumerate(lines):
        rest = [x for x in lines[i + 1 :] if x.strip()]
        if ln.startswith("#") and (not rest or rest[0].startswith("#") or "Wall time" in rest[0]):
            continue
        keep.append(ln)
    return [f"## {title}", "", _demote("\n".join(keep)).strip(), ""]


def _swing_summary(res: dict) -> str:
    """One sentence on the δ = SWING_DELTA study, computed from its results."""
    d = res["designs"]
    tracks = [n for n, r in d.items() if r["paper_level"]["tracks"]]
    unsat = [n for n, r in d.items() if r["unsaturated"]["peak_tau"] <= C.PAPER_UMAX]
    return (
        f"Designs that track at ±{C.PAPER_UMAX:g} Nm: {', '.join(tracks) or 'none'}; designs "
        f"whose unsaturated torque stays within ±{C.PAPER_UMAX:g} Nm (saturated and unsaturated "
        f"responses coincide): {', '.join(unsat) or 'none'}."
    )


def write_readme(
    out: Path,
    sims: dict,
    sat_md: str,
    sat_swing_md: str,
    res_swing: dict,
    timings: dict,
    quick: bool,
    mc: dict | None = None,
    refine: dict | None = None,
) -> Path:
    ref = json.loads((out / "reference.json").read_text())
    total = time.perf_counter() - _START[0]
    lines = [
        "# jaxacro — reproduction of Anderle, Čelikovský, Henrion & Zikmund (2010)",
        "",
        f"Generated by `python -m experiments.reproduce{' --quick' if quick else ''} "
        f"--out {out.name}` in {total:.0f} s of wall time (stages below; also in "
        f"`{cli.MANIFEST}` under this run, keys `stages` and `total_s`).",
        "",
        "Parameters: " + ", ".join(f"{k} = {v:.6g}" for k, v in ref["params"].items()),
        "",
        "## Reference step (docs/method.md §3)",
        "",
        f"a = {ref['a']:.6g} rad, T = {ref['T']:.6g} s, σ(0) = {ref['sigma0']:.6f}, "
        f"x(0) = ({', '.join(f'{v:.5f}' for v in ref['x0'])}), "
        f"x(T) = ({', '.join(f'{v:.5f}' for v in ref['xT'])}), "
        f"|τ_ref| ≤ {ref['tau_peak']:.4f} Nm.",
        "",
        "| | μ1 | μ2 | μ3 |",
        "|---|---|---|---|",
        "| min | " + " | ".join(f"{v:+.5f}" for v in ref["mu_lo"]) + " |",
        "| max | " + " | ".join(f"{v:+.5f}" for v in ref["mu_hi"]) + " |",
        "",
        "Figure: " + _links(out, ["reference.png"]),
        "",
        "## Table 1: LMI designs (docs/method.md §5–§6)",
        "",
    ]
    t1 = out / "table1.md"
    t1_md = _demote(t1.read_text().strip() if _ours(t1) else "(table1.md missing)")
    lines += [t1_md, ""]
    lines += ["Figures: " + _links(out, ["fig3_box.png", "fig4_prism.png", "fig11_hull.png"]), ""]
    lines += [
        "## Tracking simulations (docs/method.md §7; paper Figs. 5–10, 12–14)",
        "",
        "Paper's case: q(0) = q_ref(0), dq(0) = dq_ref(0)·(1 + δ), δ = (0.2, 0.2), one step "
        "[0, T] on the nominal model. ratio = ‖x(T) − x_ref(T)‖∞ / ‖x(0) − x_ref(0)‖∞; "
        f"*tracks* = no flag and ratio ≤ {C.RHO:g}.",
        "",
        "| design | ‖K‖ | unsat. peak τ2 [Nm] | unsat. final error | unsat. ratio | unsat. flags "
        "| ±10 Nm final error | ±10 Nm ratio | ±10 Nm flags | tracks (unsat / ±10) | figure |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, rec in sims.items():
        s = rec if rec["umax"] is not None else rec["companion"]
        u = rec["companion"] if rec["umax"] is not None else rec
        lines.append(
            f"| {name} | {sum(k * k for k in rec['K']) ** 0.5:.4g} | {u['peak_tau']:.4g} | "
            f"{u['final_error']:.4g} | {u['error_ratio']:.3f} | {_fmt_flags(u['flags'])} | "
            f"{s['final_error']:.4g} | {s['error_ratio']:.3f} | {_fmt_flags(s['flags'])} | "
            f"{u['tracks']} / {s['tracks']} | [png](simulate_{name}.png), "
            f"[json](simulate_{name}.json) |"
        )
    lines += [
        "",
        "## Lowest workable saturation level (paper §4: box ≈ ±25 Nm, the others ±10 Nm)",
        "",
        sat_md.strip(),
        "",
        "Figure: " + _links(out, ["saturation.png"]),
        "",
        f"### The same with the error on the swing-leg velocity only, δ = {SWING_DELTA}",
        "",
        _swing_summary(res_swing),
        "",
        sat_swing_md.strip(),
        "",
        "Figure: " + _links(out, ["saturation_swing.png"]),
        "",
        "## Singular set (Fig. 2) and walking animation (Fig. 15)",
        "",
        _links(out, ["fig2_singular_set.png", "fig15_walking.gif"]),
        "",
    ]
    lines += _demoted(out / "montecarlo.md", "Monte-Carlo robustness sweep (docs/method.md §9)")
    lines += ["Figures: " + _links(out, ["montecarlo_cdf.png", "montecarlo_success_map.png"]), ""]
    lines += _demoted(out / "refine.md", "Certified vs tuned gains (docs/method.md §9)")
    lines += _demoted(
        out / "saturation_cert.md", "Certified under the torque limit (docs/saturation.md)"
    )
    lines += _demoted(out / "gait.md", "Walking: periodic gait and Poincaré stability")
    lines += [
        "Figures: " + _links(out, ["gait_step.png", "gait_mu_hull.png", "gait_eigenvalues.png"]),
        "",
    ]
    lines += _demoted(out / "walk.md", "Walking over many steps (docs/walking.md §9)")
    lines += [
        "Figures: " + _links(out, ["walk_decay.png", "walk_hist.png", "walk_map.png", "walk.gif"]),
        "",
    ]
    lines += _demoted(out / "robustness.md", "Walking robustness scorecard (docs/robustness.md)")
    lines += _demoted(
        out / "walking_cert.md", "Certificates the walker honours (issue 23, docs/cycle.md §9)"
    )
    wc = [n for n in cli.produced(out) if n.startswith("walking_cert_") and n.endswith(".png")]
    lines += ["Figures: " + _links(out, wc), ""]
    lines += ["## Wall time per stage", "", *_stage_table(timings, total), ""]
    lines += [
        "## All figures",
        "",
    ]
    figs = [n for n in cli.produced(out) if n.endswith(".png")]
    figs += [n for n in cli.produced(out) if n.endswith(".gif")]
    lines += [f"- [{n}]({n})" for n in figs]
    return cli.write_text(out / "README.md", "\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> dict:
    parser = cli.parser(
        "experiments.reproduce", __doc__, quick="CI mode, about a minute", params=True
    )
    cli.add_out_argument(parser)
    _START[0] = time.perf_counter()
    args = parser.parse_args(argv)
    params = cli.load_params(args.params)  # fail early on a bad file
    out = cli.out_dir(args.out, params, overwrite=args.overwrite)
    timings: dict[str, float] = {}
    n = 14

    t0 = _step("reference step", 1, n)
    REF.write(out, params)
    _done(t0, timings, "reference")

    t0 = _step("Table 1 (LMI designs, certificates, Figs. 3, 4, 11)", 2, n)
    table, _ = T1.write(out, params)
    C.write_gains(out, params, C.gains_from_table(table))
    _done(t0, timings, "table1")

    t0 = _step("simulations of every design, unsaturated and ±10 Nm", 3, n)
    n_steps = QUICK_N_STEPS if args.quick else C.SIM_N_STEPS
    sims = {}
    for name in C.DESIGNS:
        sims[name] = TR.simulate_design(params, name, C.PAPER_DELTA, C.PAPER_UMAX, out, n_steps)
        s, u = sims[name], sims[name]["companion"]
        print(
            f"      {name:<12} unsat: ratio {u['error_ratio']:.3f}, peak {u['peak_tau']:.4g} "
            f"Nm; ±10 Nm: ratio {s['error_ratio']:.3f}, flags {_fmt_flags(s['flags'])}",
            flush=True,
        )
    _done(t0, timings, "simulations")

    t0 = _step("lowest workable saturation levels", 4, n)
    n_grid = 8 if args.quick else 24
    res, sat_md = SAT.write(
        out,
        params,
        n_grid=n_grid,
        gains_dir=out,
        n_steps=n_steps,
        progress=lambda m: print("    " + m, flush=True),
    )
    res_swing, sat_swing_md = SAT.write(
        out,
        params,
        name="saturation_swing",
        delta=SWING_DELTA,
        n_grid=n_grid,
        gains_dir=out,
        n_steps=n_steps,
        progress=lambda m: print("    " + m + f" (δ = {SWING_DELTA})", flush=True),
    )
    _done(t0, timings, "saturation")

    t0 = _step("Fig. 2 (singular set) and Fig. 15 (animation)", 5, n)
    TR.make_figures(
        params,
        "h2-sampling",
        C.PAPER_DELTA,
        C.PAPER_UMAX,
        out,
        n_frames=20 if args.quick else 60,
        n_steps=n_steps,
    )
    _done(t0, timings, "figures")

    t0 = _step("Monte-Carlo sweep: every design, unsaturated and ±10 Nm", 6, n)
    mc = MC.sweep(out, params, **(QUICK_MC if args.quick else {}))
    _done(t0, timings, "montecarlo")

    t0 = _step("certified vs tuned gains (projected Adam through the rollout)", 7, n)
    st = QUICK_REFINE if args.quick else RFS.STUDY
    cfg = RF.RefineConfig(steps=st.steps)
    refined = RFS.study(
        out, params, st, cfg, quick=args.quick, log=lambda m: print("    " + m, flush=True)
    )
    _done(t0, timings, "refine")

    t0 = _step("certificates under the torque limit (saturation-aware LMIs)", 8, n)
    cert, _ = SC.write(out, params, **(SC.QUICK if args.quick else SC.FULL))
    _done(t0, timings, "saturation_cert")

    t0 = _step("walking: the two-leg walker's periodic gait and its Poincaré stability", 9, n)
    gait = GAIT.write(out, quick=args.quick, progress=lambda m: print("    " + m, flush=True))
    _done(t0, timings, "gait")

    t0 = _step("walking over many steps: perturbed starts, Monte-Carlo, the GIF", 10, n)
    walk = WALK.write(out, quick=args.quick)
    _done(t0, timings, "walk")

    t0 = _step("certified vs tuned with the walking objective (docs/walking.md §10)", 11, n)
    wst = RFS.WALK_STUDY_QUICK if args.quick else RFS.WALK_STUDY
    wdoc, wlines = RFW.study(
        out,
        wst,
        RF.RefineConfig(steps=wst.steps),
        quick=args.quick,
        log=lambda m: print("    " + m, flush=True),
    )
    refined = RFW.add_to(out, refined, wdoc, wlines)
    _done(t0, timings, "refine_walking")

    t0 = _step("walking robustness scorecard (SPEC §13, docs/robustness.md)", 12, n)
    ROB.write(out, quick=args.quick)
    _done(t0, timings, "robustness")

    t0 = _step("certificates the walker honours (issue 23, docs/cycle.md §9)", 13, n)
    wcert = CW.write(out, CW.MAIN_DESIGNS, quick=args.quick)
    _done(t0, timings, "certify_walking")

    t0 = _step("README.md", 14, n)
    readme = write_readme(
        out, sims, sat_md, sat_swing_md, res_swing, timings, args.quick, mc, refined
    )
    _done(t0, timings, "readme")
    total = time.perf_counter() - _START[0]
    cli.note_run(out, stages=timings, total_s=total)

    print()
    print(sat_md)
    print(f"δ = {SWING_DELTA}:")
    print(sat_swing_md)
    print(f"wrote {readme} (total {total:.0f} s)")
    return {
        "simulations": sims,
        "saturation": res,
        "montecarlo": mc,
        "refine": refined,
        "saturation_cert": cert,
        "gait": gait,
        "walk": walk,
        "walking_cert": wcert,
        "timings": timings,
    }


if __name__ == "__main__":
    cli.run(main)

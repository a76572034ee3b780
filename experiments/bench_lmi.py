"""Benchmark of the LMI layer: designs, projector re-solves, and the same by active vertices.

    python -m experiments.bench_lmi [--repeat R] [--n-project N] --out DIR

For each design (``jaxacro.designs``): the cvxpy modelling time (problem construction, summed
over the scaling passes), the total design time (all passes, including CLARABEL), the number of
passes; minimum over R repeats. For the projector (``jaxacro.projection.Projector``, built once with
cvxpy Parameters, DPP): the build time, the first solve (which canonicalises and caches) and the
re-solve time for new targets K_t = K_H2·(1 + 5% noise) without recompiling.

Active vertices (``jaxacro.activeset``, docs/method.md §6): the H2 design on the hull of the
samples and the hull projector solved on a working set of vertices (checked at every vertex
with numpy, the violated ones added), against the full problems — time ratios measured in this
process, interleaved (full, working set, full, …), best of R for the designs, medians over the
targets for the projection; the gains compared (relative difference beside each ratio) and, for
the projection, the objective values. The projections are compared polished (docs/method.md §9:
CLARABEL's answer fixes K only to ~1e-4 on this flat objective), and the unpolished full SDP is
shown as well. The working set hands its sub-problems to CLARABEL directly; the same full
problems solved on that path (every vertex in the working set) give the algorithm's share of the
speedup (keys ``*same_path*``). Table 1's five designs are timed with the working set for the
one on the hull (the others have 6–8 vertices and are solved as they are).

Writes DIR/bench_lmi.json and DIR/bench_lmi.md.
"""

from __future__ import annotations

import argparse
import platform
import time
import warnings

import numpy as np

from experiments.common import cli
from jaxacro import activeset, designs, lmi, projection, reference

TIMED_DESIGNS = ("box", "prism", "box-min-norm", "h2-box", "h2-prism", "h2-sampling")


def _rel(a, b) -> float:
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(b))


def _targets(K, n: int, rng) -> list[np.ndarray]:
    """n target gains K·(1 + ε), ε ~ N(0, 0.05²) per entry (as after a gradient step), with
    every other one pushed out by 20% (a target the LMIs do not certify: the SDP must act)."""
    return [K * (1 + rng.normal(scale=0.05, size=4)) * (1.2 if i % 2 else 1.0) for i in range(n)]


def bench(repeat: int = 3, n_project: int = 20, seed: int = 0) -> dict:
    ref = reference.pseudo_passive_step()
    _, mu = reference.mu_samples(ref, n=designs.N_SAMPLES)
    polys = {k: designs.polytope(k, mu) for k in ("box", "prism", "hull")}
    rows = {}
    for name in TIMED_DESIGNS:
        v = polys[designs.get(name).polytope].vertices
        runs = [designs.solve(name, v) for _ in range(repeat)]
        t_cert = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            lmi.certify(runs[0].K, v, mu, Q=runs[0].Q)
            t_cert.append(time.perf_counter() - t0)
        rows[name] = {
            "n_vertices": int(v.shape[0]),
            "setup_s": min(r.setup_s for r in runs),
            "design_s": min(r.solve_s for r in runs),
            "n_passes": int(runs[0].n_passes),
            "certify_s": min(t_cert),
            "status": str(runs[0].status),
        }
    rng = np.random.default_rng(seed)
    proj_rows = {}
    bases = {}
    for poly in ("box", "hull"):
        v = polys[poly].vertices
        base = lmi.h2(v).require()
        bases[poly] = base
        t0 = time.perf_counter()
        proj = projection.Projector(v, base.Q, base.Y, samples=mu)
        build = time.perf_counter() - t0
        first = proj.project(base.K * 1.2, force_sdp=True).solve_s
        times, certified = [], 0
        for K_t in _targets(base.K, n_project, rng):
            r = proj.project(K_t, force_sdp=True)
            times.append(r.solve_s)
            certified += proj.certify(r.K, r.Q).certified
        proj_rows[poly] = {
            "n_vertices": int(v.shape[0]),
            "build_s": build,
            "first_solve_s": first,
            "resolve_min_s": float(np.min(times)),
            "resolve_median_s": float(np.median(times)),
            "n_resolves": n_project,
            "certified": int(certified),
        }
    return {
        "designs": rows,
        "projector": proj_rows,
        "active_set": bench_active_set(polys, mu, bases["hull"], repeat, n_project, rng),
        "repeat": repeat,
        "machine": {"python": platform.python_version(), "cpu": platform.processor() or "?"},
    }


def bench_active_set(polys, mu, base: lmi.LMIResult, repeat: int, n_project: int, rng) -> dict:
    """Full problems against working sets, interleaved, in this process (see module doc)."""
    v = polys["hull"].vertices
    full_t, act_t, same_t = [], [], []
    every = np.arange(v.shape[0])
    for _ in range(repeat):
        full = lmi.h2(v)
        full_t.append(full.solve_s)
        act = activeset.h2(v)
        act_t.append(act.wall_s)
        same = activeset.h2(v, seed=every)  # the full problem through the working set's path
        same_t.append(same.wall_s)
    h2_row = {
        "n_vertices": int(v.shape[0]),
        "full_s": min(full_t),
        "active_s": min(act_t),
        "speedup": min(full_t) / min(act_t),
        "K_rel_diff": _rel(act.result.K, full.K),
        "full_same_path_s": min(same_t),
        "speedup_same_path": min(same_t) / min(act_t),
        "K_rel_diff_same_path": _rel(same.result.K, full.K),
        "modelling_full_s": full.setup_s,
        "n_active": int(act.active.size),
        "rounds": act.rounds,
        "history": [list(h) for h in act.history],
        "max_residual": act.max_residual,
        "certified": bool(lmi.certify(act.result.K, v, mu, Q=act.result.Q).certified),
    }

    # Table 1's five designs: modelling + solving, the hull's by working set
    totals = {"full": [], "active": []}
    for _ in range(repeat):
        t_small = 0.0
        for name in ("box", "prism", "h2-box", "h2-prism"):
            t_small += designs.solve(name, polys[designs.get(name).polytope].vertices).solve_s
        f, w = lmi.h2(v), activeset.h2(v)
        totals["full"].append(t_small + f.solve_s)
        totals["active"].append(t_small + w.wall_s)
        totals["dK"] = _rel(w.result.K, f.K)

    # the projection: full projectors (CLARABEL's answer, and polished) and the working-set
    # projector (polished), the same targets, interleaved
    t0 = time.perf_counter()
    full_p = projection.Projector(v, base.Q, base.Y, samples=mu, polish=True)
    build_full = time.perf_counter() - t0
    raw_p = projection.Projector(v, base.Q, base.Y, samples=mu)
    t0 = time.perf_counter()
    act_p = projection.ActiveSetProjector(v, base.Q, base.Y, samples=mu)
    build_act = time.perf_counter() - t0
    same_p = projection.ActiveSetProjector(v, base.Q, base.Y, samples=mu, every_vertex=True)
    rows = []
    for K_t in [base.K * 1.2] + _targets(base.K, n_project, rng):
        c = raw_p.project(K_t, force_sdp=True)
        a = full_p.project(K_t, force_sdp=True)
        n_sub = act_p.n_subprojectors
        e = same_p.project(K_t, force_sdp=True)
        b = act_p.project(K_t, force_sdp=True)
        oa, ob = act_p.objective(K_t, a.K, a.Q), act_p.objective(K_t, b.K, b.Q)
        rows.append(
            dict(
                full=a.solve_s,
                raw=c.solve_s,
                act=b.solve_s,
                same=e.solve_s,
                dK_same=_rel(e.K, a.K),
                sizes=act_p.history[-1],
                dK=_rel(b.K, a.K),
                dK_raw=_rel(c.K, a.K),
                moved=a.distance > projection.POLISH_BELOW,
                oa=oa,
                ob=ob,
                slack=act_p.lmi_slack(b.K, b.Q),
                new_sub=act_p.n_subprojectors > n_sub,
            )
        )
    later = rows[1:]  # the first solve canonicalises and caches (reported apart)

    def med(key, sel=lambda r: True):
        x = [r[key] for r in later if sel(r)]
        return float(np.median(x)) if x else float("nan")

    moved = [r for r in rows if r["moved"]]
    obj_gap = [(r["ob"] - r["oa"]) / r["oa"] for r in moved if r["oa"] > 1e-300]
    proj_row = {
        "n_vertices": int(v.shape[0]),
        "build_full_s": build_full,
        "build_active_s": build_act,
        "first_full_s": rows[0]["full"],
        "first_active_s": rows[0]["act"],
        "resolve_full_median_s": med("full"),
        "resolve_full_unpolished_median_s": med("raw"),
        "resolve_active_median_s": med("act"),
        "resolve_active_max_s": float(max(r["act"] for r in later)),
        "resolve_active_median_moved_s": med("act", lambda r: r["moved"]),
        "resolve_full_median_moved_s": med("full", lambda r: r["moved"]),
        "resolve_active_max_no_new_set_s": float(
            max((r["act"] for r in later if not r["new_sub"]), default=float("nan"))
        ),
        "speedup": med("full") / med("act"),
        "speedup_vs_unpolished_full": med("raw") / med("act"),
        "speedup_moved": med("full", lambda r: r["moved"]) / med("act", lambda r: r["moved"]),
        "resolve_full_same_path_median_s": med("same"),
        "resolve_full_same_path_median_moved_s": med("same", lambda r: r["moved"]),
        "speedup_same_path": med("same") / med("act"),
        "speedup_moved_same_path": (
            med("same", lambda r: r["moved"]) / med("act", lambda r: r["moved"])
        ),
        "K_rel_diff_same_path_max": max(r["dK_same"] for r in rows),
        "working_set_median": float(np.median([r["sizes"][-1] for r in later])),
        "working_set_max": int(max(r["sizes"][-1] for r in rows)),
        "rounds_median": float(np.median([len(r["sizes"]) for r in later])),
        "rounds_max": int(max(len(r["sizes"]) for r in rows)),
        "K_rel_diff": max(r["dK"] for r in rows),
        "K_rel_diff_max": max(r["dK"] for r in rows),
        "K_rel_diff_unpolished_max": max(r["dK_raw"] for r in rows),
        "objective_rel_diff_max": max(obj_gap, key=abs) if obj_gap else 0.0,
        "objective_abs_diff_max": max(abs(r["ob"] - r["oa"]) for r in rows),
        "solver_gap_abs_tol": lmi.CLARABEL_OPTS["tol_gap_abs"],
        "n_targets_with_positive_objective": len(moved),
        "n_targets_moved": len(moved),
        "min_lmi_slack_active": min(r["slack"] for r in rows),
        "n_active": int(act_p.active.size),
        "n_subprojectors": act_p.n_subprojectors,
        "n_resolves": len(rows),
    }
    return {
        "h2_hull": h2_row,
        "table1_five_designs": {
            "full_s": min(totals["full"]),
            "active_s": min(totals["active"]),
            "speedup": min(totals["full"]) / min(totals["active"]),
            "K_rel_diff": totals["dK"],
        },
        "projection_hull": proj_row,
    }


def markdown(res: dict) -> str:
    lines = [
        "# LMI layer benchmark (CLARABEL via cvxpy; minimum over repeats)",
        "",
        "| design | vertices | passes | modelling [s] | design total [s] | certificate [s] |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in res["designs"].items():
        lines.append(
            f"| {name} | {r['n_vertices']} | {r['n_passes']} | {r['setup_s']:.3f} | "
            f"{r['design_s']:.3f} | {r['certify_s']:.4f} |"
        )
    lines += [
        "",
        "Projector (built once, cvxpy Parameters/DPP; targets = K_H2·(1 + 5% noise), every "
        "other one 20% out):",
        "",
        "| polytope | vertices | build [s] | first solve [s] | re-solve min / median [s] | "
        "certified |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in res["projector"].items():
        lines.append(
            f"| {name} | {r['n_vertices']} | {r['build_s']:.3f} | {r['first_solve_s']:.3f} | "
            f"{r['resolve_min_s']:.3f} / {r['resolve_median_s']:.3f} | "
            f"{r['certified']}/{r['n_resolves']} |"
        )
    a = res["active_set"]
    h, t, p = a["h2_hull"], a["table1_five_designs"], a["projection_hull"]
    lines += [
        "",
        "## Active vertices (working set, checked at every vertex with numpy)",
        "",
        "Ratios measured in this process, full and working-set solves interleaved.",
        "",
        "| problem | full [s] | working set [s] | speedup | gain rel. diff | active / all |",
        "|---|---:|---:|---:|---:|---:|",
        f"| H2 on the hull (h2-sampling) | {h['full_s']:.3f} | {h['active_s']:.3f} | "
        f"{h['speedup']:.1f} | {h['K_rel_diff']:.1e} | {h['n_active']} / {h['n_vertices']} |",
        f"| projection re-solve, hull (median; both polished) | {p['resolve_full_median_s']:.3f} | "
        f"{p['resolve_active_median_s']:.3f} | {p['speedup']:.1f} | {p['K_rel_diff']:.1e} | "
        f"{p['n_active']} / {p['n_vertices']} |",
        f"| projection re-solve, hull, targets moved (median) | "
        f"{p['resolve_full_median_moved_s']:.3f} | {p['resolve_active_median_moved_s']:.3f} | "
        f"{p['speedup_moved']:.1f} | {p['K_rel_diff']:.1e} | |",
        f"| projection re-solve vs the unpolished full SDP (median) | "
        f"{p['resolve_full_unpolished_median_s']:.3f} | {p['resolve_active_median_s']:.3f} | "
        f"{p['speedup_vs_unpolished_full']:.1f} | {p['K_rel_diff_unpolished_max']:.1e} | |",
        f"| H2 on the hull, full problem on the working set's path | "
        f"{h['full_same_path_s']:.3f} | {h['active_s']:.3f} | {h['speedup_same_path']:.1f} | "
        f"{h['K_rel_diff_same_path']:.1e} | |",
        f"| projection re-solve, full problem on the working set's path (median; moved) | "
        f"{p['resolve_full_same_path_median_s']:.3f}; "
        f"{p['resolve_full_same_path_median_moved_s']:.3f} | "
        f"{p['resolve_active_median_s']:.3f}; {p['resolve_active_median_moved_s']:.3f} | "
        f"{p['speedup_same_path']:.1f}; {p['speedup_moved_same_path']:.1f} | "
        f"{p['K_rel_diff_same_path_max']:.1e} | |",
        f"| Table 1's five designs (modelling + solving) | {t['full_s']:.3f} | "
        f"{t['active_s']:.3f} | {t['speedup']:.1f} | {t['K_rel_diff']:.1e} | |",
        "",
        f"- H2 working set: {h['rounds']} rounds, (size, violated) per round {h['history']}, "
        f"max residual {h['max_residual']:.1e}, certified {h['certified']}",
        f"- projection: {p['n_targets_moved']} of {p['n_resolves']} targets needed a move "
        f"(the others are certified by some Q and map to themselves). Both the full and the "
        f"working-set answers are polished (barrier path following from CLARABEL's answer, "
        f"docs/method.md §9); CLARABEL's own answer differs from the polished one by up to "
        f"{p['K_rel_diff_unpolished_max']:.1e} in K (last row: the K difference of the "
        f"unpolished full SDP). Objective of the working-set answer relative to the full one: "
        f"{p['objective_rel_diff_max']:+.1e} at worst; min LMI slack "
        f"{p['min_lmi_slack_active']:.1e}; slowest working-set step "
        f"{p['resolve_active_max_s']:.3f} s (nothing is compiled per working set); working "
        f"set per target: median "
        f"{p['working_set_median']:.0f}, max {p['working_set_max']} vertices, "
        f"{p['rounds_median']:.0f} (max {p['rounds_max']}) rounds",
        f"- the full designs of jaxacro.lmi go through cvxpy (H2: {h['full_s']:.2f} s, of which "
        f"{h['modelling_full_s']:.2f} s building the problem, the rest mostly cvxpy's "
        f"canonicalisation: the same problem on the direct path takes "
        f"{h['full_same_path_s']:.2f} s); the working set hands its "
        f"blocks to CLARABEL directly (activeset.conic_solve), and the rows 'on the working "
        f"set's path' solve the full problems that way too (the algorithm's share of the "
        f"speedup; same CLARABEL tolerances)",
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m experiments.bench_lmi", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--repeat", type=cli.positive_int, default=3)
    ap.add_argument("--n-project", type=cli.positive_int, default=20)
    cli.add_out_argument(ap)
    args = ap.parse_args(argv)
    out = cli.out_dir(args.out, cli.load_params(None), overwrite=args.overwrite)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        res = bench(args.repeat, args.n_project)
    cli.write_json(out / "bench_lmi.json", res)
    md = markdown(res)
    cli.write_text(out / "bench_lmi.md", md)
    print(md)
    return 0


if __name__ == "__main__":
    cli.run(main)

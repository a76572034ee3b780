"""The study behind ``experiments.table1``: Table 1 (every design of the registry, certificates,
hull counts), its markdown and Figs. 3, 4, 11. docs/method.md §5, §6, §8."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from experiments import common as C
from experiments.common import cli
from jaxacro import designs as D
from jaxacro import lmi, polytopes, reference
from jaxacro.model import Params

PAPER_PRISM = ("prism-paper", "h2-prism-paper")


def _design_entry(res: lmi.LMIResult, cert: lmi.Certificate | None) -> dict:
    d = {
        "K": None if res.K is None else [float(k) for k in res.K],
        "norm": None if res.K is None else float(np.linalg.norm(res.K)),
        "n_vertices": int(res.n_vertices),
        "certified": bool(cert.certified) if cert is not None else False,
        "margin": None if cert is None else float(cert.margin),
        "max_eig": None if cert is None else float(cert.max_eig),
        "solve_s": float(res.solve_s),
        "setup_s": float(res.setup_s),
        "status": str(res.status),
        "design": res.design,
        "n_passes": int(res.n_passes),
        "objective": res.objective,
    }
    if res.message:
        d["message"] = res.message
    return d


def _paper_prism_entry(b: D.Built, hull: polytopes.Polytope, mu: np.ndarray) -> dict:
    """The extra fields of a design on the hand-sized prism: where the samples lie, and the
    certificate of its gain (same Q) on the prism's vertices only and on the hull."""
    inside = polytopes.contains(b.polytope.vertices, mu)
    out = {
        "half_width": float(b.polytope.half_width),
        "samples_outside": int(np.sum(~inside)),
    }
    if b.result.ok:
        cv = lmi.certify(b.K, b.polytope.vertices, Q=b.result.Q)
        ch = lmi.certify(b.K, hull.vertices, mu, Q=b.result.Q)
        out |= {
            "prism_certified": bool(cv.certified),
            "prism_margin": float(cv.margin),
            "hull_certified": bool(ch.certified),
            "hull_margin": float(ch.margin),
            "hull_max_eig": float(ch.max_eig),
        }
    return out


def run(params: Params, n_samples: int, polish: bool = False) -> tuple[dict, dict]:
    """Compute Table 1; returns (json-able table, internals for the figures)."""
    t0 = time.perf_counter()
    ref = C.reference(params)  # reference.pseudo_passive_step(params), once per process
    t, mu = reference.mu_samples(ref, n=n_samples)
    ref_s = time.perf_counter() - t0
    polys = {k: D.polytope(k, mu) for k in ("box", "prism", "hull", "prism-paper")}
    designs, extra, results = {}, {}, {}
    for name in D.names():
        b = C.build_on(name, mu)  # D.build, once per process (the refinement reuses it)
        res, v = b.result, b.polytope.vertices
        entry = _design_entry(res, b.certificate)
        if name in PAPER_PRISM:
            entry |= _paper_prism_entry(b, polys["hull"], mu)
        if polish and b.design.lmi == "h2" and res.ok:
            pol = lmi.polish_h2(res, v)
            pc = lmi.certify(pol.K, v, mu, Q=pol.Q)
            entry["K_polished"] = [float(k) for k in pol.K]
            entry["polished_certified"] = bool(pc.certified)
            entry["rel_diff_polished"] = float(
                np.linalg.norm(res.K - pol.K) / np.linalg.norm(pol.K)
            )
            entry["polish_s"] = float(pol.solve_s)
        min_norm = dict(b.design.options).get("objective") == "min_norm"
        (extra if min_norm else designs)[name] = entry
        results[name] = res
    h = polys["hull"]
    pp = polys["prism-paper"]
    table = {
        "params": params.to_dict(),
        "designs": designs,
        "designs_min_norm": extra,
        "hull": {"n_samples": int(n_samples), "n_vertices": h.n_vertices, "n_facets": h.n_facets},
        "prism": {"half_width": polys["prism"].half_width, "normalised": True},
        "prism_paper": {
            "half_width": pp.half_width,
            "normalised": True,
            "samples_outside": int(np.sum(~polytopes.contains(pp.vertices, mu))),
            "n_samples": int(n_samples),
        },
        "mu_range": {"min": mu.min(axis=0).tolist(), "max": mu.max(axis=0).tolist()},
        "reference_s": ref_s,
        "solver": {"name": "CLARABEL", **lmi.CLARABEL_OPTS},
        "convention": "u = K e, e = xi - xi_ref; K = Y Q^-1; W_x = I4, W_u = 1",
    }
    return table, {"mu": mu, "t": t, "polys": polys, "results": results}


def _fmt_k(k):
    return "—" if k is None else "(" + ", ".join(f"{x:.6g}" for x in k) + ")"


def markdown(table: dict) -> str:
    lines = [
        "# Table 1 — LMI designs (u = K e)",
        "",
        "| design | K | ‖K‖ | vertices | certified | margin [1/s] | solve [s] |",
        "|---|---|---|---|---|---|---|",
    ]
    for group in ("designs", "designs_min_norm"):
        for name, d in table[group].items():
            m = "—" if d["margin"] is None else f"{d['margin']:.3g}"
            nrm = "—" if d["norm"] is None else f"{d['norm']:.6g}"
            lines.append(
                f"| {name} | {_fmt_k(d['K'])} | {nrm} | {d['n_vertices']} | "
                f"{'yes' if d['certified'] else 'NO (' + d['status'] + ')'} | {m} | "
                f"{d['solve_s']:.2f} |"
            )
    h = table["hull"]
    lines += [
        "",
        f"Hull of N = {h['n_samples']} samples: {h['n_vertices']} vertices, "
        f"{h['n_facets']} facets. Prism half-width h = {table['prism']['half_width']:.6g} "
        "(in units of the box half-extents).",
        "",
        "Notes.",
        "- box, prism: quadratic stabilisation (paper (51)) as a feasibility problem, Q ⪰ I, "
        "vertex LMIs ⪯ −I, solved by CLARABEL (zero objective, in the LQR-scaled basis): as in "
        "the paper, the gain depends on the solver (it is reproducible for a fixed CLARABEL "
        "version and settings). The deterministic variant (minimise ‖Y‖₂, a bound on ‖K‖₂ since "
        "Q ⪰ I) is listed as box-min-norm, prism-min-norm; its norms are *smaller* than H2-box's, "
        "so the paper's order box > prism > H2-box is a property of feasibility solutions.",
        "- H2: W_x = I4, W_u = 1 (docs/method.md §6); H2-sampling uses the hull vertices.",
        "- margin: guaranteed decay rate of V = eᵀQ⁻¹e, −max λ(M, P) with "
        "M = (A_i+BK)ᵀP + P(A_i+BK), over every vertex and every sample of μ(t), recomputed with "
        "numpy (not the solver); certified means all negative.",
    ]
    pp = table["prism_paper"]
    lines.append(
        f"- prism-paper, h2-prism-paper: the paper's hand-sized prism, the same construction with "
        f"the square's half-width fixed at h = {pp['half_width']:g} (box-normalised; the "
        f"auto-sized prism needs h = {table['prism']['half_width']:.5g} to contain every "
        f"sample). It leaves {pp['samples_outside']} of the {pp['n_samples']} samples of μ(t) "
        "outside the prism, so its vertex LMIs alone certify nothing about those; the margin "
        "column checks every sample too, and with the design's own P = Q⁻¹ the gains are "
        "certified on the hull as well:"
    )
    for name in PAPER_PRISM:
        d = table["designs"].get(name)
        if d is None or d["K"] is None:
            lines.append(f"  {name}: no gain ({d and d['status']}).")
            continue
        lines.append(
            f"  {name}: margin on the prism's vertices {d['prism_margin']:.3g} 1/s, on the "
            f"hull (279 vertices and every sample) {d['hull_margin']:.3g} 1/s "
            f"({'certified' if d['hull_certified'] else 'NOT certified'})."
        )
    acc = [
        (n, d["rel_diff_polished"]) for n, d in table["designs"].items() if "rel_diff_polished" in d
    ]
    lines.append(
        "- prism: the square around μ(T/2) is a square in box-normalised (μ1, μ3) coordinates "
        "(a raw-units square must reach |μ3| ≈ 2, contains points with μ1μ3 + μ2 = 0 and makes "
        "every design infeasible); see `polytopes.prism`."
    )
    if not acc:
        lines.append(
            "- H2 accuracy: run with --polish to compare CLARABEL's K with a barrier-Newton "
            "polished optimum (`lmi.polish_h2`)."
        )
    if acc:
        lines.append(
            "- H2 accuracy: relative difference of CLARABEL's K to a barrier-Newton polished "
            "optimum (`lmi.polish_h2`): " + ", ".join(f"{n} {v:.1e}" for n, v in acc) + "."
        )
    lines.append("")
    return "\n".join(lines)


def figures(internals: dict, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection
    from scipy.spatial import ConvexHull

    mu = internals["mu"]
    paths = []
    spec = [
        ("box", "fig3_box.png", "Fig. 3: μ(t) in the box"),
        ("prism", "fig4_prism.png", "Fig. 4: μ(t) in the prism"),
        ("hull", "fig11_hull.png", "Fig. 11: μ(t) and its convex hull"),
    ]
    for key, fname, title in spec:
        poly = internals["polys"][key]
        v = poly.vertices
        h = ConvexHull(v)
        fig = plt.figure(figsize=(6.4, 5.6))
        ax = fig.add_subplot(projection="3d")
        faces = [v[s] for s in h.simplices]
        is_hull = key == "hull"
        ax.add_collection3d(
            Poly3DCollection(
                faces,
                alpha=0.18 if is_hull else 0.12,
                facecolor="tab:blue",
                edgecolor="tab:blue" if is_hull else "none",
                linewidths=0.15,
                label=f"hull ({poly.n_vertices} vertices, {poly.n_facets} facets)"
                if is_hull
                else None,
            )
        )
        if not is_hull:
            # true edges: shared by two triangles with different normals
            edges = {}
            for i, s in enumerate(h.simplices):
                for a, b in ((s[0], s[1]), (s[1], s[2]), (s[0], s[2])):
                    edges.setdefault(tuple(sorted((a, b))), []).append(i)
            first = True
            for (a, b), fs in edges.items():
                eq = h.equations
                if len(fs) == 2 and np.allclose(eq[fs[0]], eq[fs[1]], atol=1e-9):
                    continue
                ax.plot(
                    *v[[a, b]].T,
                    color="tab:blue",
                    lw=1.0,
                    label=f"{key} ({poly.n_vertices} vertices)" if first else None,
                )
                first = False
            ax.scatter(*v.T, color="k", s=18, depthshade=False, label="vertices")
        ax.plot(*mu.T, color="tab:red", lw=2.5, zorder=10, label=f"μ(t), {mu.shape[0]} samples")
        ax.set_xlabel("μ1")
        ax.set_ylabel("μ2")
        ax.set_zlabel("μ3")
        ax.set_title(title)
        ax.legend(loc="upper left")
        ax.view_init(elev=22, azim=-58)
        fig.tight_layout()
        p = out / fname
        cli.save_figure(fig, p, dpi=130)
        plt.close(fig)
        paths.append(p)
    return paths


def write(
    out: Path,
    params: Params,
    n_samples: int = D.N_SAMPLES,
    polish: bool = False,
    figures_too: bool = True,
) -> tuple[dict, dict]:
    """Compute Table 1 and write DIR/table1.json, DIR/table1.md (and the figures)."""
    out = Path(out)
    table, internals = run(params, n_samples, polish=polish)
    cli.write_json(out / "table1.json", table)
    cli.write_text(out / "table1.md", markdown(table))
    if figures_too:
        figures(internals, out)
    return table, internals

"""The study behind ``experiments.gait`` (walking, part 1): the periodic gait of the two-leg walker,
μ(t), the Table 1 designs on it and their Poincaré spectra; ``write`` is what the script and the
main job call. Method: docs/walking.md.
"""

from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy.spatial import ConvexHull  # noqa: E402

from experiments import common as C  # noqa: E402
from experiments.common import cli  # noqa: E402
from jaxacro import designs  # noqa: E402
from jaxacro.errors import PolytopeError  # noqa: E402
from jaxacro.walking import gait as G  # noqa: E402
from jaxacro.walking import poincare as P  # noqa: E402
from jaxacro.walking.walker import DEFAULT_WALKER, Walker  # noqa: E402

DESIGNS = designs.PAPER_DESIGNS


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def build_designs(mu) -> dict:
    """The paper's five designs on the gait's μ samples (``jaxacro.designs``): name → Built, or
    the PolytopeError message when the design's polytope cannot be built around these samples."""
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # cvxpy's "may be inaccurate"; status kept
        for name in DESIGNS:
            try:
                out[name] = C.build_on(name, mu)  # designs.build, once per process
            except PolytopeError as err:
                # e.g. the paper's prism needs μ2 extreme at T/2 (a time-symmetric step)
                out[name] = f"no {designs.get(name).polytope}: {err}"
    return out


def _complex_list(ev) -> list:
    return [[float(np.real(z)), float(np.imag(z))] for z in ev]


def run(
    walker: Walker, a: float, T: float, degree: int, quick: bool, progress=_progress
) -> tuple[dict, dict]:
    """The gait, μ(t), the designs and their Poincaré spectra; (json record, internals)."""
    n_steps = 256 if quick else 1024
    n_mu = 100 if quick else 279
    t0 = time.perf_counter()
    progress(f"[1/3] periodic gait (a = {a}, T = {T}, degree {degree}, {n_steps} RK4 steps)")
    g = C.solved_gait(walker, a, T, degree, n_steps)  # G.solve_gait, once per process
    diag = G.diagnostics(g)
    t_gait = time.perf_counter() - t0
    progress(
        f"      peak |τ_ref| = {diag['tau_peak']:.4g} Nm, impact loss = "
        f"{diag['impact_energy_loss']:.4g} J, residual = {diag['periodicity_residual']:.2g}"
    )
    progress(f"[2/3] μ(t) ({n_mu} samples) and the Table 1 designs")
    t1 = time.perf_counter()
    t_mu, mu = G.mu_samples(g, n_mu)
    built = build_designs(mu)
    t_lmi = time.perf_counter() - t1
    progress("[3/3] Poincaré return map per design (jacfwd, finite differences, Ξ·Φ)")
    t2 = time.perf_counter()
    out_designs, spectra = {}, {}
    for name in DESIGNS:
        b = built[name]
        entry = {"K": None, "certified": False, "rho_autodiff": None, "rho_fd": None}
        entry |= {"rho_linear": None, "eigenvalues": None}
        if isinstance(b, str):
            entry |= {"status": "no_polytope", "message": b}
            progress(f"      {name:<12} no gain ({b})")
        elif b.result.ok:
            pr = P.poincare(g, b.K)
            spectra[name] = pr.eigenvalues
            entry |= {
                "status": b.result.status,
                "K": [float(k) for k in b.K],
                "certified": bool(b.certificate.certified),
                "margin": float(b.certificate.margin),
                "norm": float(np.linalg.norm(b.K)),
                "rho_autodiff": pr.rho_autodiff,
                "rho_fd": pr.rho_fd,
                "rho_linear": pr.rho_linear,
                "eigenvalues": _complex_list(pr.eigenvalues),
                "stable": bool(pr.rho_autodiff < 1),
                "M_max_abs_diff_fd": float(np.max(np.abs(pr.M_autodiff - pr.M_fd))),
                "M_max_abs_diff_linear": float(np.max(np.abs(pr.M_autodiff - pr.M_linear))),
            }
            progress(
                f"      {name:<12} ρ = {pr.rho_autodiff:.6f} (fd {pr.rho_fd:.6f}, "
                f"linear {pr.rho_linear:.6f}), certified {b.certificate.certified}"
            )
        else:
            entry |= {"status": b.result.status, "message": b.result.message}
            progress(f"      {name:<12} no gain ({b.result.status})")
        out_designs[name] = entry
    pr0 = P.poincare(g, np.zeros(4))
    t_poinc = time.perf_counter() - t2
    record = {
        "walker": {**walker.to_dict(), "theta": [float(v) for v in walker.to_theta()[:5]]},
        "gait": {
            "a": g.a,
            "T": g.T,
            "x0": [float(v) for v in g.x0],
            "w_coeffs": [float(c) for c in g.w_coeffs],
            **diag,
            "n_steps": n_steps,
            "integrator": "RK4, fixed step T/n_steps",
        },
        "designs": out_designs,
        "zero_gain": {
            "rho": pr0.rho_autodiff,
            "eigenvalues": _complex_list(pr0.eigenvalues),
            "note": "K = 0: w = w_ref, the feedback linearisation alone",
        },
        "mu": {
            "n_samples": int(n_mu),
            "min": mu.min(axis=0).tolist(),
            "max": mu.max(axis=0).tolist(),
            "controllability_min": float(np.min(np.abs(mu[:, 0] * mu[:, 2] + mu[:, 1]))),
        },
        "polytopes": {
            name: (
                {"n_vertices": b.polytope.n_vertices, "n_facets": b.polytope.n_facets}
                if not isinstance(b, str)
                else {"error": b}
            )
            for name, b in built.items()
        },
        "eigenvalue_format": "[re, im], by decreasing modulus, of the return-map Jacobian",
        "coordinates": "x = (q1, q2, dq1, dq2); u = K e, e = xi - xi_ref(t); clock restarts at "
        "every impact",
        "timings_s": {"gait": t_gait, "designs": t_lmi, "poincare": t_poinc},
        "quick": bool(quick),
    }
    return record, {"gait": g, "t_mu": t_mu, "mu": mu, "spectra": spectra, "designs": built}


def gait_figure(g: G.Gait, path: Path) -> Path:
    """q, dq and τ_ref over two steps: the impact at t = T jumps dq and relabels q."""
    n = G.step_index(g)
    t, x, tau = np.asarray(g.t[: n + 1]), np.asarray(g.x[: n + 1]), np.asarray(g.tau[: n + 1])
    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for k, lab in ((0, "step 1"), (1, "step 2")):
        tt = t + k * g.T
        ls = "-" if k == 0 else "--"
        axes[0].plot(tt, x[:, 0], "tab:blue", ls=ls, label=f"q1 ({lab})")
        axes[0].plot(tt, x[:, 1] - np.pi, "tab:orange", ls=ls, label=f"q2 − π ({lab})")
        axes[1].plot(tt, x[:, 2], "tab:blue", ls=ls, label=f"dq1 ({lab})")
        axes[1].plot(tt, x[:, 3], "tab:orange", ls=ls, label=f"dq2 ({lab})")
        axes[2].plot(tt, tau, "k", ls=ls, label=f"τ_ref ({lab})")
    for ax in axes:
        ax.axvline(g.T, color="grey", lw=0.8)
        ax.legend(fontsize=7, ncol=2)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("angle [rad]")
    axes[1].set_ylabel("velocity [rad/s]")
    axes[2].set_ylabel("hip torque [Nm]")
    axes[2].set_xlabel("time [s] (impact and relabelling at t = T, grey)")
    axes[0].set_title(f"periodic gait: a = {g.a} rad, T = {g.T} s")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def mu_hull_figure(mu, path: Path) -> Path:
    """μ(t) along the gait inside the convex hull of its samples."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    h = ConvexHull(mu)
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    ax.add_collection3d(
        Poly3DCollection(mu[h.simplices], alpha=0.15, facecolor="tab:green", edgecolor="none")
    )
    ax.plot(mu[:, 0], mu[:, 1], mu[:, 2], "k", lw=1.5, label="μ(t), t ∈ [0, T]")
    ax.scatter(*mu[0], color="tab:blue", label="μ(0)")
    ax.scatter(*mu[-1], color="tab:red", label="μ(T)")
    ax.set_xlabel("μ1 [1/s]")
    ax.set_ylabel("μ2 [1/(kg m²)]")
    ax.set_zlabel("μ3 [s/(kg m²)]")
    ax.set_title(f"μ(t) along the gait and its hull ({len(h.vertices)} vertices)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def eigenvalue_figure(spectra: dict, path: Path) -> Path:
    """Return-map eigenvalues of each design and the unit circle."""
    fig, ax = plt.subplots(figsize=(6, 6))
    th = np.linspace(0, 2 * np.pi, 400)
    ax.plot(np.cos(th), np.sin(th), "k", lw=1, label="unit circle")
    markers = "osD^v"
    for (name, ev), mk in zip(spectra.items(), markers, strict=False):
        rho = float(np.max(np.abs(ev)))
        ax.scatter(ev.real, ev.imag, marker=mk, s=40, label=f"{name} (ρ = {rho:.3f})", alpha=0.8)
    ax.set_aspect("equal")
    lim = max(1.1, max((float(np.max(np.abs(ev))) for ev in spectra.values()), default=1) * 1.1)
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_xlabel("Re λ")
    ax.set_ylabel("Im λ")
    ax.set_title("eigenvalues of the return-map Jacobian")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _fmt(vals, spec: str) -> str:
    return ", ".join(format(v, spec) for v in vals)


def markdown(rec: dict) -> str:
    w, g = rec["walker"], rec["gait"]
    lines = [
        "# Walking, part 1: the periodic gait and its Poincaré stability",
        "",
        f"Walker: m = {w['m']} kg, l = {w['l']} m, b = {w['b']} m, I_c = {w['I_c']:.6g} kg m², "
        f"m_H = {w['m_H']} kg, g = {w['g']} m/s²; θ = ({_fmt(w['theta'], '.6g')}).",
        "",
        f"Gait: a = {g['a']} rad, T = {g['T']} s, x_ref(0) = "
        f"({', '.join(f'{v:.6f}' for v in g['x0'])}), w_ref coefficients (ascending) = "
        f"({', '.join(f'{v:.6g}' for v in g['w_coeffs'])}).",
        "",
        "| quantity | value |",
        "|---|---|",
        f"| peak abs τ_ref [Nm] | {g['tau_peak']:.4g} |",
        f"| energy lost at the impact [J] | {g['impact_energy_loss']:.6g} |",
        f"| energy injected by the hip per step [J] | {g['energy_injected']:.6g} |",
        f"| periodicity residual max abs(Δ(x(T)) − x(0)) | {g['periodicity_residual']:.2g} |",
        f"| impulse (F_x, F_y) [N s] | ({g['impulse']['Fx']:.4g}, {g['impulse']['Fy']:.4g}) |",
        f"| abs(F_x)/F_y (friction needed) | {g['Fx_over_Fy']:.3g} |",
        f"| old stance foot lift-off speed [m/s] | {g['lift_off_speed']:.4g} |",
        f"| scuff depth before mid-step [mm] | {1e3 * g['scuff_depth']:.3g} |",
        f"| min abs s(q) along the step | {g['s_min']:.4g} |",
        f"| in the Lemma 2.1 region throughout | {g['in_lemma_region']} |",
        f"| early touchdown after mid-step | {g['early_touchdown']} |",
        "",
        "## Designs on the gait's μ(t) and the return map",
        "",
        "| design | K | certified | ρ (jacfwd) | ρ (finite diff.) | ρ (Ξ·Φ) | stable |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, d in rec["designs"].items():
        if d["K"] is None:
            lines.append(
                f"| {name} | — ({d['status']}: {d.get('message', '')}) | no | — | — | — | — |"
            )
            continue
        k = "(" + ", ".join(f"{v:.4g}" for v in d["K"]) + ")"
        lines.append(
            f"| {name} | {k} | {'yes' if d['certified'] else 'NO'} | {d['rho_autodiff']:.6f} | "
            f"{d['rho_fd']:.6f} | {d['rho_linear']:.6f} | {'yes' if d['stable'] else 'NO'} |"
        )
    z = rec["zero_gain"]
    lines += [
        "",
        f"Without feedback (K = 0, w = w_ref) ρ = {z['rho']:.4g}: the gait itself is unstable; "
        "every design above makes the cycle contract if its ρ < 1.",
        "",
        "Eigenvalues (by decreasing modulus; one is 0: the image of the return map lies on the "
        "post-impact surface):",
        "",
    ]
    for name, d in rec["designs"].items():
        if d["eigenvalues"]:
            ev = ", ".join(f"{re:.4g}{im:+.4g}i" for re, im in d["eigenvalues"])
            lines.append(f"- {name}: {ev}")
    lines += [
        "",
        "![gait](gait_step.png) ![mu](gait_mu_hull.png) ![eigenvalues](gait_eigenvalues.png)",
        "",
        "Method: docs/walking.md.",
    ]
    return "\n".join(lines) + "\n"


def write(
    out: Path,
    walker: Walker = DEFAULT_WALKER,
    a: float = G.DEFAULT_GAIT_A,
    T: float = G.DEFAULT_GAIT_T,
    degree: int = 1,
    quick: bool = False,
    progress=_progress,
) -> dict:
    """Runs the study and writes DIR/gait.json, DIR/gait.md and the three figures; the record."""
    rec, internals = run(walker, a, T, degree, quick, progress)
    cli.write_json(out / "gait.json", rec)
    cli.write_text(out / "gait.md", markdown(rec))
    for fig, name, data in (
        (gait_figure, "gait_step.png", internals["gait"]),
        (mu_hull_figure, "gait_mu_hull.png", internals["mu"]),
        (eigenvalue_figure, "gait_eigenvalues.png", internals["spectra"]),
    ):
        with cli.atomic(out / name) as tmp:
            fig(data, tmp)
    progress(f"wrote {out / 'gait.json'}, gait.md and 3 figures")
    return rec

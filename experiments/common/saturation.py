"""The study behind ``experiments.saturation``: the lowest workable saturation level of each
design for one initial error (docs/method.md §7, §8), its markdown and figure."""

from __future__ import annotations

import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from experiments import common as C  # noqa: E402
from experiments.common import cli  # noqa: E402
from jaxacro import rollout as RO  # noqa: E402


def _evaluate(params, ref, K, x0, x_ref_T, e0, x_unsat_T, u_max, n_steps):
    # the same compiled program as the simulations (trajectory rollout, located switches)
    tr = RO.rollout(params, ref, K, x0, cfg=RO.SIMULATION.replace(n_steps=n_steps), u_max=u_max)
    failed = bool(tr.flags.failed)
    xT = np.asarray(tr.x[-1])
    err = float(np.max(np.abs(xT - x_ref_T)))
    dev = float(np.max(np.abs(xT - x_unsat_T))) if x_unsat_T is not None else 0.0
    return {
        "umax": u_max,
        "final_error": err,
        "ratio": err / e0,
        "deviation_ratio": dev / e0,
        "failed": failed,
        "tracks": bool(RO.tracks(failed, err, e0)),
        "tolerant": (not failed) and dev <= C.TOL_SAT * e0,
    }


def study(
    params,
    designs=C.DESIGNS,
    delta=C.PAPER_DELTA,
    n_steps: int = C.SIM_N_STEPS,
    n_grid: int = 24,
    gains_dir=None,
    progress=print,
) -> dict:
    ref = C.reference(params)
    x0 = RO.initial_state(ref, delta)
    x_ref0, x_ref_T = np.asarray(ref.x[0]), np.asarray(ref.x[-1])
    e0 = float(np.max(np.abs(np.asarray(x0) - x_ref0)))
    out = {}
    for name in designs:
        t0 = time.perf_counter()
        K = C.gain(params, name, gains_dir)
        un = RO.rollout(params, ref, K, x0, cfg=RO.SIMULATION.replace(n_steps=n_steps))
        x_un_T = np.asarray(un.x[-1])
        peak = float(np.max(np.abs(np.asarray(un.tau))))

        def evaluate(u, K=K, x_un_T=x_un_T):
            return _evaluate(params, ref, K, x0, x_ref_T, e0, x_un_T, u, n_steps)

        levels = list(np.geomspace(2.0, max(peak, 2.5), n_grid))
        grid = [evaluate(float(u)) for u in levels]
        unsat = _evaluate(params, ref, K, x0, x_ref_T, e0, x_un_T, None, n_steps)
        grid.append(unsat)
        rec = {
            "K": K,
            "norm": float(np.linalg.norm(K)),
            "unsaturated": unsat | {"peak_tau": peak},
            "paper_level": evaluate(C.PAPER_UMAX),
            "grid": grid,
            "lowest_tracking": C.lowest_level(grid, "tracks", evaluate),
            "lowest_tolerant": C.lowest_level(grid, "tolerant", evaluate),
        }
        out[name] = rec
        progress(f"  saturation: {name:<12} done in {time.perf_counter() - t0:.1f} s")
    return {
        "delta": list(delta),
        "initial_error": e0,
        "rho": C.RHO,
        "tol_sat": C.TOL_SAT,
        "n_steps": n_steps,
        "designs": out,
    }


def _lvl(d):
    if d is None:
        return "none"
    # an open lower bracket: the smallest grid level already succeeds
    return f"≤ {d['level']:.3g}" if d["bracket"][0] is None else f"{d['level']:.3g}"


def markdown(res: dict) -> str:
    lines = [
        "| design | ‖K‖ | unsat. peak τ2 [Nm] | unsat. ratio | ±10 Nm ratio | ±10 Nm flags "
        "| lowest u_max, tracks [Nm] | lowest u_max, tolerant [Nm] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, d in res["designs"].items():
        u, p = d["unsaturated"], d["paper_level"]
        lines.append(
            f"| {name} | {d['norm']:.4g} | {u['peak_tau']:.4g} | {u['ratio']:.3f} | "
            f"{p['ratio']:.3f} | {'FAILED' if p['failed'] else '-'} | "
            f"{_lvl(d['lowest_tracking'])} | {_lvl(d['lowest_tolerant'])} |"
        )
    lines += [
        "",
        f"ratio = ‖x(T) − x_ref(T)‖∞ / ‖x(0) − x_ref(0)‖∞ for δ = {tuple(res['delta'])} "
        f"(initial error {res['initial_error']:.4g}). *tracks*: no flag and ratio ≤ "
        f"{res['rho']:g}; *tolerant*: no flag and ‖x_sat(T) − x_unsat(T)‖∞ ≤ "
        f"{res['tol_sat']:g}·‖x(0) − x_ref(0)‖∞. Lowest level: the smallest L such that the "
        'criterion holds for every u_max ≥ L (grid + bisection); "none": the unsaturated '
        "run itself fails it.",
    ]
    return "\n".join(lines) + "\n"


def figure(res: dict, path) -> None:
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.5), constrained_layout=True)
    for name, d in res["designs"].items():
        g = [e for e in d["grid"] if e["umax"] is not None]
        u = [e["umax"] for e in g]
        (line,) = ax[0].loglog(u, [e["ratio"] for e in g], "-o", ms=3, label=name)
        ax[0].axhline(d["unsaturated"]["ratio"], color=line.get_color(), ls=":", lw=1)
        ax[1].loglog(
            u,
            [max(e["deviation_ratio"], 1e-6) for e in g],
            "-o",
            ms=3,
            label=name,
            color=line.get_color(),
        )
        bad = [e for e in g if e["failed"]]
        if bad:
            ax[0].plot([e["umax"] for e in bad], [e["ratio"] for e in bad], "x", color="r")
    ax[0].axhline(res["rho"], color="k", lw=1.5, label=f"tracks: ratio ≤ {res['rho']:g}")
    ax[1].axhline(res["tol_sat"], color="k", lw=1.5, label=f"tolerant: ≤ {res['tol_sat']:g}")
    for a in ax:
        a.axvline(C.PAPER_UMAX, color="0.5", ls="--", lw=1, label="±10 Nm (paper)")
        a.set_xlabel("saturation level u_max [Nm]")
        a.grid(alpha=0.3, which="both")
        a.legend(fontsize=8)
    ax[0].set(
        ylabel="‖x(T) − x_ref(T)‖∞ / ‖x(0) − x_ref(0)‖∞",
        title="final tracking error (dotted: unsaturated; ×: flagged)",
    )
    ax[1].set(
        ylabel="‖x_sat(T) − x_unsat(T)‖∞ / ‖x(0) − x_ref(0)‖∞",
        title="effect of saturation on the final state",
    )
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write(out: Path, params, name: str = "saturation", **study_kw) -> tuple[dict, str]:
    """Run :func:`study` and write DIR/NAME.json, DIR/NAME.md, DIR/NAME.png; (result, markdown)."""
    out = Path(out)
    res = study(params, **study_kw)
    cli.write_json(out / f"{name}.json", res)
    md = markdown(res)
    cli.write_text(out / f"{name}.md", md)
    with cli.atomic(out / f"{name}.png") as tmp:
        figure(res, tmp)
    return res, md

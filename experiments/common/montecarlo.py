"""The study behind ``experiments.montecarlo``: robustness sweeps of the designs (success rate,
peak torque, final error) and their report; docs/method.md §9."""

from __future__ import annotations

import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from experiments import common as C  # noqa: E402
from experiments.common import cli  # noqa: E402
from jaxacro import distributed as dist  # noqa: E402
from jaxacro import montecarlo as mc  # noqa: E402
from jaxacro import rollout as ro  # noqa: E402

N_DEFAULT = 2048  # trajectories per design and level (the published sweep)
CHUNK_DEFAULT = 512  # trajectories per compiled batch
LEVELS_DEFAULT = (None, C.PAPER_UMAX)  # unsaturated and the paper's ±10 Nm


def level_name(u) -> str:
    """'none' for an unsaturated level, else the number."""
    return "none" if u is None else f"{u:g}"


def run_sweeps(
    params,
    ref,
    gains: dict,
    levels,
    sample: mc.Sample,
    *,
    n_steps: int,
    chunk: int,
    rho: float,
    tol: float,
    locate: bool = True,
    verbose: bool = True,
) -> dict:
    """{(design, level name): Outcome} for every design and saturation level."""
    out = {}
    for name, K in gains.items():
        for u in levels:
            label = f"{name:12s} u_max={level_name(u):>5s}"
            prog = mc.progress_printer(label) if verbose else None
            out[(name, level_name(u))] = dist.evaluate(  # mc.evaluate, over all processes
                params,
                ref,
                K,
                sample,
                u_max=u,
                cfg=ro.RolloutConfig(n_steps=n_steps, locate_switches=locate),
                chunk=chunk,
                rho=rho,
                tol=tol,
                progress=prog,
            )
    return out


def plot_cdfs(outcomes: dict, designs, levels, path) -> None:
    fig, axes = plt.subplots(
        len(levels), 3, figsize=(16, 3.6 * len(levels)), squeeze=False, constrained_layout=True
    )
    for i, lv in enumerate(levels):
        for name in designs:
            o = outcomes[(name, lv)]
            ok = ~(o.singular | o.nonfinite | o.fell)
            for j, v in enumerate((o.peak_tau[ok], o.final_error[ok], o.sat_fraction[ok])):
                if v.size == 0 or (j == 2 and lv == "none"):
                    continue
                v = np.sort(np.maximum(v, 1e-16) if j < 2 else v)
                axes[i, j].step(
                    v,
                    np.arange(1, v.size + 1) / o.success.size,
                    where="post",
                    label=f"{name} ({100 * ok.mean():.0f}% flag-free)",
                )
        sat = "unsaturated" if lv == "none" else f"|τ2| ≤ {lv} Nm"
        axes[i, 0].set(
            xscale="log",
            xlabel="peak |τ2| over the step [Nm]",
            ylabel="fraction of all trajectories",
            title=f"peak torque CDF, {sat}",
        )
        axes[i, 1].set(
            xscale="log",
            xlabel="final error ‖x(T) − x_ref(T)‖∞ [rad, rad/s]",
            ylabel="fraction of all trajectories",
            title=f"final error CDF, {sat}",
        )
        axes[i, 2].set(
            xlabel="fraction of the step with |τ2| = u_max",
            ylabel="fraction of all trajectories",
            title=f"time saturated CDF, {sat}",
            xlim=(0, 1),
        )
        if lv == "none":
            axes[i, 2].text(
                0.5,
                0.5,
                "no saturation",
                ha="center",
                va="center",
                transform=axes[i, 2].transAxes,
                color="0.4",
            )
        for ax in axes[i]:
            ax.grid(alpha=0.3, which="both")
            ax.set_ylim(0, 1.02)
        axes[i, 1].legend(fontsize=8, loc="upper left")
    fig.suptitle(
        "Monte-Carlo sweep: CDFs over flag-free trajectories (curves end below 1 "
        "by the flagged fraction)"
    )
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_success_map(outcomes: dict, sample: mc.Sample, designs, levels, path) -> None:
    nd = len(designs)
    fig, axes = plt.subplots(
        len(levels),
        nd,
        figsize=(3.2 * nd + 0.5, 3.3 * len(levels)),
        squeeze=False,
        sharex=True,
        sharey=True,
        constrained_layout=True,
    )
    d = 100 * sample.delta_dq
    size = max(1.0, min(12.0, 6000.0 / sample.n))
    for i, lv in enumerate(levels):
        for j, name in enumerate(designs):
            o = outcomes[(name, lv)]
            ax = axes[i, j]
            flagged = o.singular | o.nonfinite | o.fell
            miss = ~flagged & ~o.success
            for mask, col, lab in (
                (o.success, "tab:green", "success"),
                (miss, "tab:orange", "final error > initial"),
                (flagged, "tab:red", "flagged"),
            ):
                ax.scatter(d[mask, 0], d[mask, 1], s=size, c=col, label=lab, linewidths=0)
            sat = "no sat." if lv == "none" else f"±{lv} Nm"
            ax.set_title(f"{name}, {sat}: {100 * o.success.mean():.1f}%", fontsize=10)
            if i == len(levels) - 1:
                ax.set_xlabel("δ1 [% of dq1_ref(0)]")
            if j == 0:
                ax.set_ylabel("δ2 [% of dq2_ref(0)]")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=3, markerscale=3)
    fig.suptitle("Success over the initial velocity errors (δ1, δ2)")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_markdown(record: dict, path) -> None:
    c = record["config"]
    lines = [
        "# Monte-Carlo robustness sweep",
        "",
        f"N = {c['n']} per design and level, seed {c['seed']}; "
        f"velocity errors ±{100 * c['dq_span']:g}%, "
        f"position errors ±{c['q_span']:g} rad, plant mismatch ±{c['mismatch_pct']:g}% "
        f"(controller nominal); RK4 with {c['n_steps']} steps.",
        "",
        f"Success: {record['criterion']}",
        "",
        "| design | u_max [Nm] | success | flagged | peak τ mean | peak τ p95 | peak τ max "
        "| ‖x(T)−x_ref(T)‖∞ p50 | p95 | max | ‖e(T)‖₂/‖e(0)‖₂ p50 | time saturated (mean) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in record["results"]:
        s = r["stats"]
        lines.append(
            f"| {r['design']} | {r['u_max']} | {100 * s['success_rate']:.1f}% | "
            f"{100 * s['flagged']:.1f}% | {s['peak_tau']['mean']:.3g} | "
            f"{s['peak_tau']['p95']:.3g} | "
            f"{s['peak_tau']['max']:.3g} | {s['final_error']['p50']:.2e} | "
            f"{s['final_error']['p95']:.2e} | {s['final_error']['max']:.2e} | "
            f"{s['error_ratio']['p50']:.3g} | "
            f"{100 * s['sat_fraction']['mean']:.1f}% |"
        )
    lines += [
        "",
        "Peak torque [Nm], final errors and time saturated are over flag-free "
        "trajectories; torque peaks are of the applied (saturated) τ2.",
        f"Wall time {record['wall_s']:.1f} s.",
    ]
    cli.write_text(path, "\n".join(lines) + "\n")


def sweep(
    out: Path,
    params,
    designs=C.DESIGNS,
    n: int = N_DEFAULT,
    levels=LEVELS_DEFAULT,
    mismatch_pct: float = 0.0,
    dq_span: float = 0.2,
    q_span: float = 0.0,
    seed: int = 0,
    rho: float = ro.RHO,
    tol: float = mc.DEFAULT_TOL,
    n_steps: int = ro.MONTE_CARLO.n_steps,
    chunk: int = CHUNK_DEFAULT,
    locate: bool = True,
    verbose: bool = True,
) -> dict:
    """Every design × saturation level on one seeded sample; writes DIR/montecarlo.json, .md,
    .npz and the two figures; returns the JSON record."""
    designs = [C.check_design(d) for d in designs]
    out = Path(out)
    t0 = time.perf_counter()
    ref = C.reference(params)
    gains = dist.from_main(  # solved once, on process 0 (one process: just the call)
        lambda: {name: C.gain(params, name, out) for name in designs},
        {name: np.zeros(4) for name in designs},
    )
    sample = mc.draw(n, seed, dq_span, q_span, mismatch_pct / 100)
    levels = list(dict.fromkeys(levels))  # de-duplicated, order kept
    outcomes = run_sweeps(
        params,
        ref,
        gains,
        levels,
        sample,
        n_steps=n_steps,
        chunk=chunk,
        rho=rho,
        tol=tol,
        locate=locate,
        verbose=verbose,
    )
    lv_names = [level_name(u) for u in levels]
    criterion = (
        f"no flag (singular |s(q)| < {ro.MONTE_CARLO.s_min:g}, nonfinite, fell |q1| ≥ π/2) "
        f"and ‖x(T) − x_ref(T)‖∞ ≤ {rho:g}·‖x(0) − x_ref(0)‖∞ + {tol:g}"
    )
    record = {
        "config": {
            "designs": designs,
            "n": n,
            "u_max": lv_names,
            "mismatch_pct": mismatch_pct,
            "dq_span": dq_span,
            "q_span": q_span,
            "seed": seed,
            "rho": rho,
            "tol": tol,
            "n_steps": n_steps,
            "locate_switches": locate,
            "chunk": chunk,
            "params": params.to_dict(),
        },
        "criterion": criterion,
        "gains": gains,
        "results": [
            {"design": d, "u_max": lv, "stats": mc.statistics(outcomes[(d, lv)])._asdict()}
            for d in designs
            for lv in lv_names
        ],
    }
    if not dist.is_main_process():  # the outcomes are merged on every process; 0 writes
        return record
    record["processes"] = dist.process_count()
    with cli.atomic(out / "montecarlo_cdf.png") as tmp:
        plot_cdfs(outcomes, designs, lv_names, tmp)
    with cli.atomic(out / "montecarlo_success_map.png") as tmp:
        plot_success_map(outcomes, sample, designs, lv_names, tmp)
    with cli.atomic(out / "montecarlo.npz") as tmp:
        np.savez_compressed(
            tmp,
            delta_dq=sample.delta_dq,
            delta_q=sample.delta_q,
            plant_rel=sample.plant_rel,
            **{
                f"{d}|{lv}|{f}": getattr(outcomes[(d, lv)], f)
                for d in designs
                for lv in lv_names
                for f in mc.Outcome._fields
            },
        )
    record["wall_s"] = time.perf_counter() - t0
    cli.write_json(out / "montecarlo.json", record)
    write_markdown(record, out / "montecarlo.md")
    return record

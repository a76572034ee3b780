"""Certified vs tuned with the walking objective (docs/walking.md §10): refine gains designed on
the gait's μ(t) by projected Adam through the multi-step rollout (``walking.tuning.walk_loss``),
every iterate certified on the gait's polytope; compare start and tuned gain on held-out walking
cases (steps survived, walk rate, peak torque per step, error after k steps, Poincaré ρ).

``study`` returns the record stored under refine.json's ``walking`` key and the lines of the
refine.md section; ``add_to`` merges both into a directory's refine.json and refine.md.
"""

from __future__ import annotations

import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from experiments.common import cli  # noqa: E402
from experiments.common import refine as RFS  # noqa: E402
from experiments.common import walk as W  # noqa: E402
from jaxacro import designs as D  # noqa: E402
from jaxacro import lmi, projection  # noqa: E402
from jaxacro import refine as RF  # noqa: E402
from jaxacro import walking as Wk  # noqa: E402
from jaxacro.errors import InputError  # noqa: E402
from jaxacro.walking import gait as G  # noqa: E402
from jaxacro.walking import sweep as SW  # noqa: E402

WALK_STEPS = 4  # k: steps in the loss
EVAL_STEPS = {False: W.FULL["steps"], True: W.QUICK["steps"]}  # held-out steps N (quick: True)


def loss_config(
    walk_steps: int = WALK_STEPS, w_track: float | None = None, temp=None, step_min=None
):
    """:class:`jaxacro.walking.tuning.WalkLossConfig` with k = walk_steps, the walk study's RK4
    grid and the guard's step_min [m] (None: the gait's default; docs/walking.md §3)."""
    base = Wk.WalkLossConfig()
    lc = base.loss._replace(
        **({} if w_track is None else {"w_track": w_track}),
        **({} if temp is None else {"temp": temp}),
    )
    wc = Wk.WalkConfig(
        n_per_step=W.FULL["n_per_step"],
        max_steps=walk_steps,
        record_nodes=True,
        step_min=step_min,
    )
    return base._replace(loss=lc, walk=wc)


def _quantile(v, q):
    return float(np.percentile(v, q)) if np.size(v) else None


def evaluate(g, K, x0s, u_max, n_steps: int, k: int, step_min=None) -> dict:
    """The held-out walking record of one gain at one torque limit (None: unsaturated).

    steps_survived_mean, steps_hist, walk_rate (and the walkers' peak |τ| median / p95) as
    ``walk.json``'s Monte-Carlo; peak_tau_per_step: median and p95 over the trajectories that
    complete step n of that step's peak |τ|, n = 1 … N; reach_k: the share that completes k
    steps; err_ratio_k_median / _p95: ‖x⁺_k − x_ref(0)‖ / ‖x⁺_0 − x_ref(0)‖ over those.
    """
    res = SW.walk_many(g, K, x0s, u_max, n_steps, W.FULL["n_per_step"], step_min=step_min)
    stats, _ = SW.mc_statistics(g, res, n_steps)
    done = res["completed"]
    peaks = [res["peak_tau"][done[:, n], n] for n in range(n_steps)]
    err = SW.walk_errors(g, res["x_plus"])
    reach = res["steps_survived"] >= k
    ratio = err[reach, k] / err[reach, 0]
    return {
        "u_max": u_max,
        "steps_survived_mean": float(np.mean(res["steps_survived"])),
        **stats,
        "peak_tau_per_step": {
            "median": [_quantile(p, 50) for p in peaks],
            "p95": [_quantile(p, 95) for p in peaks],
        },
        "reach_k": float(np.mean(reach)),
        "err_ratio_k_median": _quantile(ratio, 50),
        "err_ratio_k_p95": _quantile(ratio, 95),
    }


def run_start(name, b, g, poly, mu, st, cfg, loss_cfg, x_train, x_held, n_eval, log) -> dict:
    """Refine one start (a :class:`jaxacro.designs.Built` on the gait) and evaluate both gains."""
    res = b.result
    cset = projection.Projector(poly.vertices, res.Q, res.Y, margin=st.margin, samples=mu)
    log(
        f"[walking {name}] K0 = {np.array2string(res.K, precision=2)}; projecting onto the "
        f"gait's {poly.name} LMIs ({poly.n_vertices} vertices), margin γ = {st.margin}; "
        f"loss over {loss_cfg.walk.max_steps} steps"
    )
    t0 = time.perf_counter()
    objective = Wk.walking_objective(g.walker, g, loss_cfg)
    out = RF.refine(res, x_train, cset, objective=objective, cfg=cfg, log=log)
    rec = RFS.run_record(name, out, time.perf_counter() - t0)
    k = loss_cfg.walk.max_steps
    for key, K, Q in (("start", out.K0, res.Q), ("tuned", out.K, out.Q)):
        cert = lmi.certify(K, poly.vertices, mu, Q=Q)
        sm = loss_cfg.walk.step_min
        ev = {W.umax_key(u): evaluate(g, K, x_held, u, n_eval, k, sm) for u in (None, st.u_max)}
        rec[key] = {
            "K": K,
            "Q": Q,
            "rho": W.rho(g, K),
            "certificate_margin": float(cert.margin),
            "certified": bool(cert.certified),
            "heldout": ev,
        }
        h = ev["none"]
        log(
            f"[walking {name}] {key}: ρ = {rec[key]['rho']:.4f}, margin {cert.margin:.2e}; "
            f"held-out: steps survived {h['steps_survived_mean']:.2f}, walk rate "
            f"{h['walk_rate']:.3f} (±{st.u_max:g} Nm: {ev[W.umax_key(st.u_max)]['walk_rate']:.3f})"
            f", peak τ step 1 median {_g(h['peak_tau_per_step']['median'][0])} Nm"
        )
    rec["history"] = RFS.history_record(out.history)
    return rec


def _g(v, f="{:.3g}"):
    return "—" if v is None else f.format(v)


def study(
    out: Path,
    st: RFS.StudyConfig = RFS.WALK_STUDY,
    cfg: RF.RefineConfig = RF.RefineConfig(steps=RFS.WALK_STUDY.steps),
    loss_cfg: Wk.WalkLossConfig | None = None,
    quick: bool = False,
    log=print,
    gait: G.Gait | None = None,
    n_eval: int | None = None,
) -> tuple[dict, list]:
    """Certified vs tuned with the walking objective for every start of ``st`` that has a gain on
    the gait; writes the figures, returns (the ``walking`` record, the refine.md lines)."""
    out = Path(out)
    t_all = time.perf_counter()
    loss_cfg = loss_config() if loss_cfg is None else loss_cfg
    n_eval = EVAL_STEPS[quick] if n_eval is None else int(n_eval)
    k = loss_cfg.walk.max_steps
    if n_eval < k:
        raise InputError(f"the held-out walks ({n_eval} steps) must cover the loss's {k} steps")
    g = W.default_gait(W.FULL["gait_n"]) if gait is None else gait
    builds = W.gait_builds(g, st.starts)
    if not builds:
        raise InputError(f"none of {', '.join(st.starts)} has a gain on the gait")
    _, mu = G.mu_samples(g, W.GAIT_N_MU)
    poly = D.polytope(st.polytope, mu)
    x_train = SW.initial_states(g, RF.sample_deltas(st.n_train, st.seed, st.delta_bound))
    x_held = SW.initial_states(g, RF.sample_deltas(st.n_heldout, st.seed + 1, st.delta_bound))
    records = {}
    for name, b in builds.items():
        records[name] = run_start(
            name, b, g, poly, mu, st, cfg, loss_cfg, x_train, x_held, n_eval, log
        )
        _plot(records[name], k, out / f"refine_walking_{name.replace('-', '_')}.png")
    main = next(iter(records.values()))
    lc = loss_cfg.loss
    doc = {
        "main_start": main["design"],
        "start": main["start"],
        "tuned": main["tuned"],
        "history": main["history"],
        "starts": records,
        "skipped": [n for n in st.starts if n not in builds],
        "polytope": {"name": poly.name, "n_vertices": poly.n_vertices, "vertices": poly.vertices},
        "gait": {"a": g.a, "T": g.T, "x0": np.asarray(g.x0).tolist()},
        "settings": {
            "walk_steps": k,
            "eval_steps": n_eval,
            "n_per_step": loss_cfg.walk.n_per_step,
            "train_u_max": loss_cfg.u_max,
            "steps": cfg.steps,
            "lr": cfg.lr,
            "w_track": lc.w_track,
            "temp": lc.temp,
            "tau_scale": lc.tau_scale,
            "tau_cap": lc.tau_cap,
            "fail_penalty": lc.fail_penalty,
            "margin": st.margin,
            "u_max": st.u_max,
            "train": st.n_train,
            "heldout": st.n_heldout,
            "seed_train": st.seed,
            "seed_heldout": st.seed + 1,
            "delta_bound": st.delta_bound,
            "walk_tol": SW.WALK_TOL,
            "quick": quick,
        },
        "objective": (
            "smax over the first walk_steps steps' RK4 nodes (completed steps) of "
            "tau_cap*tanh(|tau|/tau_cap) / tau_scale + w_track * mean (|x+_k - x_ref(0)| / "
            "|x+_0 - x_ref(0)|)^2 (fail_penalty if the k steps are not completed); "
            "docs/walking.md §10"
        ),
        "wall_s": time.perf_counter() - t_all,
    }
    return doc, markdown(doc)


def markdown(doc: dict) -> list:
    """The refine.md section of the walking objective."""
    s = doc["settings"]
    k, N, u = s["walk_steps"], s["eval_steps"], s["u_max"]
    lines = [
        "",
        "## Certified vs tuned with the walking objective (docs/walking.md §10)",
        "",
        f"Gait a = {doc['gait']['a']} rad, T = {doc['gait']['T']} s; starts designed on its "
        f"μ(t), every iterate certified on the gait's {doc['polytope']['name']} LMIs "
        f"({doc['polytope']['n_vertices']} vertices, γ = {s['margin']}). Loss: smooth peak "
        f"torque over the first {k} steps plus {s['w_track']} × the squared error ratio after "
        f"them, {s['steps']} projected-Adam steps on {s['train']} training starts (seed "
        f"{s['seed_train']}), gradient by forward mode through the {k}-step rollout. Held out: "
        f"{s['heldout']} starts (seed {s['seed_heldout']}), δ uniform in ±"
        f"{100 * s['delta_bound']:g}%, walked {N} steps; walks = {N} steps and the error below "
        f"{s['walk_tol']:g} of its start; peak τ per step: median / p95 over the trajectories "
        f"that complete the step; error ratio ‖x⁺_{k} − x_ref(0)‖/‖x⁺_0 − x_ref(0)‖ over those "
        f"that complete {k} steps.",
        "",
        f"| start | gain | ρ | margin [1/s] | u_max | steps survived | walk rate | reach {k} "
        f"| peak τ step 1 / {k} median [Nm] | peak τ step 1 / {k} p95 [Nm] | error ratio after "
        f"{k} median / p95 |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in doc["starts"].items():
        for key in ("start", "tuned"):
            gk = r[key]
            for uk, h in gk["heldout"].items():
                med, p95 = h["peak_tau_per_step"]["median"], h["peak_tau_per_step"]["p95"]
                lines.append(
                    f"| {name} | {key} | {gk['rho']:.3f} | {gk['certificate_margin']:.2e} | "
                    f"{uk} | {h['steps_survived_mean']:.2f} | {h['walk_rate']:.3f} | "
                    f"{h['reach_k']:.3f} | {_g(med[0])} / {_g(med[k - 1])} | "
                    f"{_g(p95[0])} / {_g(p95[k - 1])} | {_g(h['err_ratio_k_median'])} / "
                    f"{_g(h['err_ratio_k_p95'])} |"
                )
    same = [n for n, r in doc["starts"].items() if r["best_it"] == 0]
    if same:
        lines += [
            "",
            f"No iterate lowered the training loss below the start's for {', '.join(same)}: "
            "the tuned gain is the start.",
        ]
    if doc["skipped"]:
        lines += ["", f"No gain on the gait (not refined): {', '.join(doc['skipped'])}."]
    lines += ["", f"(±{u:g} Nm rows: u_max = {u:g}; walking refinement {doc['wall_s']:.0f} s.)"]
    for name in doc["starts"]:
        lines += ["", f"![walking refinement](refine_walking_{name.replace('-', '_')}.png)"]
    return lines


def _plot(rec: dict, k: int, path) -> None:
    h = rec["history"]
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
    ax[0].plot(h["it"], h["loss"], "k.-", label="loss")
    ax[0].plot(h["it"], h["peak_smooth"], ":", label="smooth peak [Nm]")
    ax[0].set_yscale("log")
    ax[0].set(xlabel="iteration", title="training (walking objective)")
    ax[0].legend(fontsize=8)
    for key, c in (("start", "C0"), ("tuned", "C3")):
        for uk, ls in (("none", "-"), ("10", "--")):
            ev = rec[key]["heldout"].get(uk)
            if ev is None:
                continue
            med = np.array([np.nan if v is None else v for v in ev["peak_tau_per_step"]["median"]])
            ax[1].plot(np.arange(1, med.size + 1), med, ls, color=c, label=f"{key}, u_max {uk}")
    ax[1].axvline(k, color="0.5", lw=0.8, ls=":")
    ax[1].set(xlabel="step n", ylabel="median peak |τ| [Nm]", title="held-out peak torque")
    ax[1].legend(fontsize=7)
    for off, (key, c) in zip((-0.2, 0.2), (("start", "C0"), ("tuned", "C3")), strict=True):
        hist = np.asarray(rec[key]["heldout"]["none"]["steps_hist"])
        ax[2].bar(np.arange(hist.size) + off, hist, width=0.4, color=c, label=key)
    ax[2].set(xlabel="steps survived (unsaturated)", ylabel="held-out starts", title="survival")
    ax[2].legend(fontsize=8)
    fig.suptitle(f"walking objective from {rec['design']}")
    fig.tight_layout()
    cli.save_figure(fig, path, dpi=100)
    plt.close(fig)


def add_to(out: Path, step_doc: dict, doc: dict, lines: list) -> dict:
    """Rewrites refine.json as ``step_doc`` (the step objective's record, every key kept) plus
    the key ``walking`` = ``doc``, and appends the section ``lines`` to refine.md."""
    out = Path(out)
    merged = {**step_doc, "walking": doc}
    cli.write_json(out / "refine.json", merged)
    md = (out / "refine.md").read_text().rstrip("\n").splitlines()
    cli.write_text(out / "refine.md", "\n".join(md + lines) + "\n")
    return merged

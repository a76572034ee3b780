"""Walking, part 2: many steps of the hybrid closed loop from perturbed starts, per design
(docs/walking.md §9).

The study behind ``python -m experiments.walk``: the default gait and its designs, the nominal
drift over 50 steps, the recorded cases (δ = (0.2, 0.2) and (0, 0.2), unsaturated and at ±10 Nm),
the Monte-Carlo sweep of steps survived, and the figures (error decay, histogram, success map,
GIF). The sweep itself (starts from δ, perturbed walkers, the chunked and distributed drivers,
``walks``) is the library's ``jaxacro.walking.sweep``; this module holds the presets, records,
figures and printing.

Conventions (written into walk.md):
  error at impact n: ‖x⁺ₙ − x_ref(0)‖₂, n = 0 the initial state (before any impact);
    ``err_per_step`` lists n = 0 … steps_survived.
  ``peak_tau_per_step``: max |τ| over each step attempted (the failing step included).
  ``flags``: name → the step (0-based) where it tripped, null if never.
  walks: all N steps completed and err_N ≤ 1e-3 · err_0.
  ``peak_tau_median`` / ``peak_tau_p95``: over the trajectories that walk, of max |τ| over the
    N steps (null when none walks).
  ``by_u_max`` keys: "none" (unsaturated) and the level in Nm formatted with ``%g`` ("10").
  guard: touchdown at the first downward zero of max(h, step_min − x_sw) (docs/walking.md §3);
    ``step_min`` [m] is recorded (default 0.1 · 2 l sin a of the gait).
  ``starts``: per design and torque limit, its first N_STARTS Monte-Carlo starts with their
    post-impact states (steps_survived + 1 rows), ``walks`` and ``status`` (the first flag
    that tripped, or "ok"), so that an independent walker can replay them.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.animation import FuncAnimation, PillowWriter  # noqa: E402

from experiments import common as C  # noqa: E402
from experiments.common import cli  # noqa: E402
from jaxacro import designs as D  # noqa: E402
from jaxacro import distributed as dist
from jaxacro import montecarlo as MC
from jaxacro import walking as Wk
from jaxacro.errors import InputError, PolytopeError, SolverError
from jaxacro.integrators import rk4
from jaxacro.model import dynamics
from jaxacro.walking import gait as G
from jaxacro.walking import impact
from jaxacro.walking import poincare as P
from jaxacro.walking import sweep as SW
from jaxacro.walking.walker import DEFAULT_WALKER, positions

CASE_DELTAS = ((0.2, 0.2), (0.0, 0.2))
U_MAX = 10.0  # Nm
MC_SPAN = 0.2  # δ uniform in ±20%
NOMINAL_STEPS = 50
MAX_MISMATCH = 30.0  # percent; keeps b ≤ l for every draw
N_STARTS = 64  # Monte-Carlo starts recorded per design and torque limit (walk.json "starts")

FULL = {"steps": 30, "mc_n": 2048, "mc_chunk": 256, "n_per_step": 128, "gait_n": 256}
QUICK = {"steps": 10, "mc_n": 64, "mc_chunk": 64, "n_per_step": 128, "gait_n": 256}


def _progress(msg: str) -> None:
    if dist.is_main_process():  # one progress stream for a sweep over several processes
        print(msg, file=sys.stderr, flush=True)


def umax_key(u_max: float | None) -> str:
    """The key of ``by_u_max``: "none" or the level with %g ("10")."""
    return "none" if u_max is None else f"{u_max:g}"


def check_mismatch(pct: float) -> float:
    """--mismatch PCT in [0, 30]; InputError otherwise."""
    if not (math.isfinite(pct) and 0 <= pct <= MAX_MISMATCH):
        raise InputError(f"--mismatch must be between 0 and {MAX_MISMATCH:g} percent, got {pct}")
    return float(pct)


GAIT_N_MU = 100  # μ(t) samples of the gait the designs are built on


def default_gait(n_steps: int) -> G.Gait:
    """The default walker's gait on an RK4 grid of n_steps (solved once per process)."""
    return C.solved_gait(DEFAULT_WALKER, n_steps=n_steps)


def gait_builds(g: G.Gait, names, n_mu: int = GAIT_N_MU) -> dict:
    """name → :class:`jaxacro.designs.Built` for the designs of ``names`` that have a gain on
    this gait's μ(t) (n_mu samples).

    A design whose polytope cannot be built around the samples (the prisms on a step that is not
    time-symmetric, docs/walking.md §7) or whose LMI finds no gain is left out.
    """
    _, mu = G.mu_samples(g, n_mu)
    out = {}
    for name in names:
        try:
            b = C.build_on(name, mu)  # D.build, once per process for these samples
        except PolytopeError:
            continue
        if b.result.ok:
            out[name] = b
    return out


def gait_designs(g: G.Gait, names, n_mu: int = GAIT_N_MU) -> dict:
    """name → gain K (4,) of :func:`gait_builds`."""
    return {n: np.asarray(b.K, dtype=float) for n, b in gait_builds(g, names, n_mu).items()}


def rho(g: G.Gait, K) -> float:
    """Spectral radius of the return map's Jacobian at the gait (``poincare``, jacfwd)."""
    return float(np.max(np.abs(np.linalg.eigvals(P.jacobian_autodiff(g, K)))))


def _case_record(g, res, i, delta, u_max) -> dict:
    s = int(res["steps_survived"][i])
    n = res["completed"].shape[1]
    err = SW.walk_errors(g, res["x_plus"][i, : s + 1])
    tried = min(s + 1, n)
    return {
        "delta": [float(v) for v in delta],
        "u_max": u_max,
        "steps_survived": s,
        "err_per_step": err.tolist(),
        "peak_tau_per_step": res["peak_tau"][i, :tried].tolist(),
        "flags": {
            name: (None if int(v) < 0 else int(v))
            for name, v in zip(Wk.Flags._fields, res["flags"][i], strict=True)
        },
    }


def start_records(name, K, u_max, res, walks, n: int = N_STARTS) -> list:
    """walk.json "starts": the first n Monte-Carlo starts of one design and torque limit."""
    out = []
    for i in range(min(n, res["steps_survived"].shape[0])):
        s = int(res["steps_survived"][i])
        out.append(
            {
                "design": name,
                "u_max": u_max,
                "K": [float(v) for v in K],
                "x0": res["x_plus"][i, 0].tolist(),
                "steps_survived": s,
                "walks": bool(walks[i]),
                "status": SW.first_flag(res["flags"][i]),
                "x_plus": res["x_plus"][i, : s + 1].tolist(),
            }
        )
    return out


def run(
    design: str | None,
    steps: int | None,
    quick: bool,
    mismatch: float = 0.0,
    seed: int = 0,
    mc_n: int | None = None,
    progress=_progress,
    step_min: float | None = None,
) -> tuple[dict, dict]:
    """The whole study; (the walk.json record, internals for the figures). step_min [m]: the
    guard's (docs/walking.md §3), None for the gait's default 0.1 · 2 l sin a."""
    sz = dict(QUICK if quick else FULL)
    if steps is not None:
        sz["steps"] = int(steps)
    if mc_n is not None:
        sz["mc_n"] = int(mc_n)
        sz["mc_chunk"] = min(sz["mc_chunk"], int(mc_n))
    mismatch = check_mismatch(mismatch)
    names = (D.get(design).name,) if design else D.PAPER_DESIGNS
    N, nps = sz["steps"], sz["n_per_step"]
    timings = {}
    t0 = time.perf_counter()
    progress(f"[1/4] gait (RK4 grid {sz['gait_n']}) and the designs {', '.join(names)}")
    g = default_gait(sz["gait_n"])
    impact.check_step_min(step_min, g.walker, g.a)
    sm = float(impact.default_step_min(g.walker, g.a)) if step_min is None else float(step_min)
    gains = gait_designs(g, names)
    gains = dist.from_main(lambda: gains, gains)  # process 0's gains on every process
    if not gains:
        raise InputError(f"no gain for {', '.join(names)} on the default gait")
    timings["gait_designs"] = time.perf_counter() - t0
    first = next(iter(gains.values()))
    t1 = time.perf_counter()
    progress(f"[2/4] nominal gait over {NOMINAL_STEPS} steps")
    nom = SW.walk_many(
        g, first, SW.initial_states(g, [(0.0, 0.0)] * 2), None, NOMINAL_STEPS, nps, step_min=sm
    )
    e_nom = SW.walk_errors(g, nom["x_plus"][0])
    drift = float(e_nom[-1] / NOMINAL_STEPS)
    nominal = {
        "drift_per_step": drift,
        "design": next(iter(gains)),
        "steps_survived": int(nom["steps_survived"][0]),
        "max_err": float(np.max(e_nom)),
    }
    timings["nominal"] = time.perf_counter() - t1
    progress(f"      steps survived {nominal['steps_survived']}, drift {drift:.3g} per step")
    sample = MC.draw(sz["mc_n"], seed, dq_span=MC_SPAN, mismatch=mismatch / 100)
    rel = sample.plant_rel[:, : len(SW.PLANT_FIELDS)]
    out, internals = {}, {"gait": g, "mc": {}, "cases": {}, "delta": sample.delta_dq}
    starts = []
    for name, K in gains.items():
        t2 = time.perf_counter()
        r = rho(g, K)
        progress(f"[3/4] {name}: ρ = {r:.4f}; cases over {N} steps")
        cases = []
        for u in (None, U_MAX):
            res = SW.walk_many(g, K, SW.initial_states(g, CASE_DELTAS), u, N, nps, step_min=sm)
            internals["cases"][(name, umax_key(u))] = res
            for i, d in enumerate(CASE_DELTAS):
                cases.append(_case_record(g, res, i, d, u))
                progress(
                    f"      δ = {d}, u_max = {u}: {cases[-1]['steps_survived']} steps, "
                    f"final error {cases[-1]['err_per_step'][-1]:.3g}"
                )
        progress(f"[4/4] {name}: Monte-Carlo, {sz['mc_n']} starts, mismatch {mismatch:g}%")
        by_u = {}
        for u in (None, U_MAX):
            mis = rel if mismatch > 0 else None  # perturbed walkers only with --mismatch
            res = SW.walk_sweep(g, K, sample.delta_dq, u, N, nps, sz["mc_chunk"], mis, sm)
            by_u[umax_key(u)], walks = SW.mc_statistics(g, res, N)
            starts += start_records(name, K, u, res, walks)
            internals["mc"][(name, umax_key(u))] = (res["steps_survived"], walks)
            progress(f"      u_max = {u}: walk rate {by_u[umax_key(u)]['walk_rate']:.3f}")
        out[name] = {
            "K": K.tolist(),
            "rho": r,
            "cases": cases,
            "montecarlo": {"n": sz["mc_n"], "mismatch": mismatch, "by_u_max": by_u},
        }
        timings[name] = time.perf_counter() - t2
    record = {
        "designs": out,
        "nominal": nominal,
        "step_min": sm,
        "n_steps": N,
        "starts": starts,
        "gait": {
            "a": g.a,
            "T": g.T,
            "x0": np.asarray(g.x0).tolist(),
            "w_coeffs": np.asarray(g.w_coeffs).tolist(),
            "n_steps": sz["gait_n"],
            "walker": g.walker.to_dict(),
        },
        "config": {
            **sz,
            "seed": seed,
            "u_max_levels": [None, U_MAX],
            "walk_tol": SW.WALK_TOL,
            "mc_span": MC_SPAN,
            "mismatch_fields": list(SW.PLANT_FIELDS),
            "error": "||x_plus_n - x_ref(0)||_2, n = 0 the initial state",
            "by_u_max_keys": "'none' = unsaturated, else the level in Nm (%g)",
            "quick": bool(quick),
        },
        "timings_s": timings,
    }
    return record, internals


# --------------------------------------------------------------------------------------------
# the dense path of a recorded walk (for the animation)


@jax.jit
def _step_path(g, K, x_plus, t_c, u_max):
    """RK4 states and torques at FRAMES + 1 times over [0, t_c] of one step."""
    h = t_c / FRAMES

    def field(x, t):
        return dynamics(g.walker, x, Wk.controller_torque(g, K, x, t, u_max))

    step = rk4(field, h)

    def body(x, k):
        x1 = step(x, k * h)
        return x1, x1

    _, xs = jax.lax.scan(body, x_plus, jnp.arange(FRAMES, dtype=x_plus.dtype))
    xs = jnp.concatenate([x_plus[None], xs])
    ts = h * jnp.arange(FRAMES + 1)
    tau = jax.vmap(lambda x, t: Wk.controller_torque(g, K, x, t, u_max))(xs, ts)
    return xs, tau


FRAMES = 8  # animation frames per step


def walking_path(g, K, res: dict, i: int, u_max, n_steps: int) -> dict:
    """World positions of the walker over the first n_steps steps of trajectory i of ``res``
    (a ``jaxacro.walking.sweep.walk_many`` result): frames of (stance foot, hip, swing foot),
    torque, step."""
    u = jnp.asarray(np.inf if u_max is None else u_max)
    foot = np.zeros(2)
    frames = []
    for n in range(n_steps):
        xs, tau = _step_path(
            g, jnp.asarray(K), jnp.asarray(res["x_plus"][i, n]), res["t_touchdown"][i, n], u
        )
        for x, t in zip(np.asarray(xs), np.asarray(tau), strict=True):
            p = positions(g.walker, x[:2], foot=foot)
            frames.append(
                (np.asarray(p["stance_foot"]), np.asarray(p["hip"]), np.asarray(p["swing_foot"]))
                + (float(t), n + 1)
            )
        x_minus = np.asarray(xs[-1])
        foot = foot + np.asarray(positions(g.walker, x_minus[:2])["swing_foot"]) * [1.0, 0.0]
    return {"frames": frames, "l": float(g.walker.l)}


# figures, report and the writer

GIF_STEPS = 10


def decay_figure(rec: dict, path) -> None:
    names = list(rec["designs"])
    fig, axes = plt.subplots(1, len(names), figsize=(5 * len(names), 4), squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        d = rec["designs"][name]
        for c in d["cases"]:
            e = np.asarray(c["err_per_step"])
            lab = f"δ = ({c['delta'][0]:g}, {c['delta'][1]:g}), u_max = {c['u_max'] or 'none'}"
            ax.semilogy(np.arange(len(e)), np.maximum(e, 1e-16), "o-", ms=3, label=lab)
        e0 = d["cases"][0]["err_per_step"][0]
        n = np.arange(len(max((c["err_per_step"] for c in d["cases"]), key=len)))
        ax.semilogy(n, e0 * d["rho"] ** n, "k--", label=f"err₀ ρⁿ, ρ = {d['rho']:.3f}")
        ax.set(title=name, xlabel="impact n", ylabel="‖x⁺ₙ − x_ref(0)‖")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    cli.save_figure(fig, path, dpi=100)
    plt.close(fig)


def _grid(internals: dict):
    keys = list(internals["mc"])
    return keys, plt.subplots(len(keys) // 2, 2, figsize=(9, 3.2 * (len(keys) // 2)), squeeze=False)


def hist_figure(internals: dict, n_steps: int, path) -> None:
    keys, (fig, axes) = _grid(internals)
    for ax, key in zip(axes.flat, keys, strict=True):
        s, walks = internals["mc"][key]
        ax.hist(s, bins=np.arange(n_steps + 2) - 0.5, color="tab:blue")
        ax.set(
            title=f"{key[0]}, u_max = {key[1]}: walks {100 * np.mean(walks):.1f}%",
            xlabel=f"steps survived (cap {n_steps})",
            ylabel="count",
        )
    fig.tight_layout()
    cli.save_figure(fig, path, dpi=90)
    plt.close(fig)


def map_figure(internals: dict, n_steps: int, path) -> None:
    keys, (fig, axes) = _grid(internals)
    d = internals["delta"]
    for ax, key in zip(axes.flat, keys, strict=True):
        s, walks = internals["mc"][key]
        sc = ax.scatter(d[:, 0], d[:, 1], c=s, s=6, cmap="viridis", vmin=0, vmax=n_steps)
        ax.scatter(d[walks, 0], d[walks, 1], s=14, facecolors="none", edgecolors="r", lw=0.5)
        ax.set(title=f"{key[0]}, u_max = {key[1]}", xlabel="δ1", ylabel="δ2")
        fig.colorbar(sc, ax=ax, label="steps survived (red ring: walks)")
    fig.tight_layout()
    cli.save_figure(fig, path, dpi=90)
    plt.close(fig)


def walking_gif(path_data: dict, title: str, path) -> None:
    """The walker in world coordinates: stance leg blue, swing leg orange, ground grey."""
    frames, l = path_data["frames"], path_data["l"]  # noqa: E741
    xs = np.array([f[1][0] for f in frames])
    fig, ax = plt.subplots(figsize=(6, 2.4))
    ax.axhline(0.0, color="0.5", lw=1)
    ax.set(xlim=(xs.min() - 1.2 * l, xs.max() + 1.2 * l), ylim=(-0.05, 1.3 * l), aspect="equal")
    ax.set_xlabel("forward position [m]")
    (stance,) = ax.plot([], [], "-", color="tab:blue", lw=3, label="stance leg")
    (swing,) = ax.plot([], [], "-", color="tab:orange", lw=3, label="swing leg")
    (hipm,) = ax.plot([], [], "ko", ms=6)
    (feet,) = ax.plot([], [], "kx", ms=4, alpha=0.5)
    text = ax.text(0.01, 0.95, "", transform=ax.transAxes, va="top", fontsize=8)
    ax.legend(loc="upper right", fontsize=7)
    ax.set_title(title, fontsize=8)
    touch = []

    def draw(k):
        f0, hip, f1, tau, n = frames[k]
        if not touch or touch[-1][0] != f0[0]:
            touch.append(f0)
        stance.set_data([f0[0], hip[0]], [f0[1], hip[1]])
        swing.set_data([hip[0], f1[0]], [hip[1], f1[1]])
        hipm.set_data([hip[0]], [hip[1]])
        feet.set_data([p[0] for p in touch], [p[1] for p in touch])
        text.set_text(f"step {n}   hip torque τ = {tau:+.2f} Nm")
        return stance, swing, hipm, feet, text

    anim = FuncAnimation(fig, draw, frames=len(frames), blit=False)
    with cli.atomic(path) as tmp:
        anim.save(tmp, writer=PillowWriter(fps=12), dpi=70)
    plt.close(fig)


def _g(v) -> str:
    return "—" if v is None else f"{v:.3g}"


def markdown(rec: dict) -> str:
    cfg, nom = rec["config"], rec["nominal"]
    N = cfg["steps"]
    lines = [
        "# Walking, part 2: many steps from perturbed starts",
        "",
        f"Gait a = {rec['gait']['a']} rad, T = {rec['gait']['T']} s (default walker); RK4 with "
        f"T/{cfg['n_per_step']} steps, touchdown located inside the step (docs/walking.md §9) "
        f"at the first downward zero of max(h, step_min − x_sw), step_min = "
        f"{1e3 * rec['step_min']:.3g} mm (docs/walking.md §3).",
        "",
        f"Nominal gait ({nom['design']}, {NOMINAL_STEPS} steps): {nom['steps_survived']} "
        f"steps walked, drift ‖x⁺₅₀ − x_ref(0)‖/50 = {nom['drift_per_step']:.3g} per step "
        f"(max error {nom['max_err']:.3g}).",
        "",
        "Error at impact n: ‖x⁺ₙ − x_ref(0)‖₂ (n = 0: the initial state). Cases over "
        f"{N} steps; u_max 'none' = unsaturated.",
        "",
        "| design | ρ | δ | u_max [Nm] | steps survived | error after 1 / 5 / last | "
        "peak abs τ step 1 / max [Nm] | flags |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, d in rec["designs"].items():
        for c in d["cases"]:
            e = c["err_per_step"]
            pick = [e[min(1, len(e) - 1)], e[min(5, len(e) - 1)], e[-1]]
            tripped = ", ".join(f"{k}@{v}" for k, v in c["flags"].items() if v is not None)
            lines.append(
                f"| {name} | {d['rho']:.3f} | ({c['delta'][0]:g}, {c['delta'][1]:g}) | "
                f"{c['u_max'] or 'none'} | {c['steps_survived']} | "
                f"{' / '.join(f'{v:.2g}' for v in pick)} | "
                f"{c['peak_tau_per_step'][0]:.3g} / {max(c['peak_tau_per_step']):.3g} | "
                f"{tripped or '—'} |"
            )
    mc0 = next(iter(rec["designs"].values()))["montecarlo"]
    lines += [
        "",
        f"## Monte-Carlo: {mc0['n']} starts, δ uniform in ±{100 * cfg['mc_span']:g}%, "
        f"mismatch ±{mc0['mismatch']:g}% on {', '.join(cfg['mismatch_fields'])}, "
        f"seed {cfg['seed']}, cap N = {N}",
        "",
        f"walk_rate: share that completes N steps with err_N ≤ {cfg['walk_tol']:g} · err_0. "
        "Keys of by_u_max: 'none' (unsaturated) and the level in Nm ('10'). Peak torque: per "
        "walking trajectory the max abs τ over the N steps; median and 95th percentile over the "
        "trajectories that walk (— if none does).",
        "",
        "| design | u_max | walk rate | mean steps | peak abs τ median / p95 [Nm] |",
        "|---|---|---|---|---|",
    ]
    for name, d in rec["designs"].items():
        for key, s in d["montecarlo"]["by_u_max"].items():
            h = np.asarray(s["steps_hist"])
            mean = float(np.sum(h * np.arange(len(h))) / max(h.sum(), 1))
            lines.append(
                f"| {name} | {key} | {s['walk_rate']:.3f} | {mean:.2f} | "
                f"{_g(s['peak_tau_median'])} / {_g(s['peak_tau_p95'])} |"
            )
    lines += [
        "",
        "![decay](walk_decay.png)",
        "",
        "![histogram](walk_hist.png) ![success map](walk_map.png)",
        "",
        "![walking](walk.gif)",
        "",
        "Method: docs/walking.md §9.",
    ]
    return "\n".join(lines) + "\n"


def _gif_case(rec: dict, internals: dict):
    """The recorded case that walks longest (the nominal start if none walks ten steps)."""
    best = None
    for name, d in rec["designs"].items():
        for c in d["cases"]:
            if c["steps_survived"] >= GIF_STEPS and (best is None or c["u_max"] is not None):
                best = (name, c)
    return best


def write(
    out,
    design: str | None = None,
    steps: int | None = None,
    quick: bool = False,
    mismatch: float = 0.0,
    seed: int = 0,
    mc_n: int | None = None,
    step_min: float | None = None,
) -> dict:
    """Runs the study and writes DIR/walk.json, walk.md, the three figures and walk.gif."""
    rec, internals = run(design, steps, quick, mismatch, seed, mc_n, step_min=step_min)
    sm = rec["step_min"]
    if not dist.is_main_process():  # the Monte-Carlo outcomes are merged everywhere; 0 writes
        return rec
    rec["processes"] = dist.process_count()
    N = rec["config"]["steps"]
    cli.write_json(out / "walk.json", rec)
    decay_figure(rec, out / "walk_decay.png")
    hist_figure(internals, N, out / "walk_hist.png")
    map_figure(internals, N, out / "walk_map.png")
    g = internals["gait"]
    nps = rec["config"]["n_per_step"]
    pick = _gif_case(rec, internals)
    if pick is not None:
        name, c = pick
        K = np.asarray(rec["designs"][name]["K"])
        res = SW.walk_many(
            g, K, SW.initial_states(g, [c["delta"]] * 2), c["u_max"], GIF_STEPS, nps, step_min=sm
        )
        title = f"{name}, δ = {tuple(c['delta'])}, u_max = {c['u_max'] or 'none'}"
    else:
        name = rec["nominal"]["design"]
        K = np.asarray(rec["designs"][name]["K"])
        res = SW.walk_many(
            g, K, SW.initial_states(g, [(0.0, 0.0)] * 2), None, GIF_STEPS, nps, step_min=sm
        )
        title = f"{name}, nominal start (no recorded case walks {GIF_STEPS} steps)"
    u = None if pick is None else pick[1]["u_max"]
    walking_gif(walking_path(g, K, res, 0, u, GIF_STEPS), title, out / "walk.gif")
    cli.write_text(out / "walk.md", markdown(rec))
    _progress(f"wrote {out / 'walk.json'}, walk.md, 3 figures and walk.gif")
    return rec


# --------------------------------------------------------------------------------------------
# throughput of the multi-step rollout (experiments.benchmark)

BENCH = {"n_steps": 10, "batches": (256, 1024), "n_single": 32, "repeats": 3}
# quick: 10 steps at batch 256, the shape the walking peers use (one compiled program)
BENCH_QUICK = {"n_steps": 10, "batches": (256,), "n_single": 8, "repeats": 2}


def _best_time(fn, repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best


def throughput(
    design: str = "h2-sampling",
    quick: bool = False,
    seed: int = 0,
    log=_progress,
    with_peers: bool = True,
) -> dict:
    """Trajectory-steps per second of the batched walk (``walk_bench.jaxacro_walk``) against
    ``walking.walk`` (compiled once, called one start at a time from Python) on the same starts,
    then the walking peers, jaxacro's accuracy and the gradient's cost
    (``walk_bench.walking_peers``; with_peers=False: scipy only, no numba or diffrax).

    Starts: δ uniform in ±20% (the Monte-Carlo's), unsaturated, N steps, ``walk_bench.METHOD``
    (T/128 RK4 steps, or the DOP853 kernel); the design (or H2-box where it has no gain on the
    gait). Both are compiled first and timed best of ``repeats``; one at a time waits for each
    result before the next call. The single results must equal the batched ones (post-impact
    states to 1e-9, steps survived exactly) or an error is raised.

    Returns {n_steps, batch (the fastest batch), batched_traj_steps_per_s (its rate),
    single_traj_steps_per_s, batched_over_single, rows: [{batch, traj_steps_per_s}], design,
    n_single, n_per_step} and the keys of ``walk_bench.walking_peers``: peers,
    speedup_vs_scipy, gradient_over_forward, accuracy, gradient, timing, targets,
    jaxacro_traj_steps_per_s, skipped.
    """
    import math

    from experiments.common import walk_bench as WB

    if with_peers:
        WB.start_numba_compile()  # meanwhile XLA compiles the walk
    sz = BENCH_QUICK if quick else BENCH
    N, nps = sz["n_steps"], FULL["n_per_step"]
    g = default_gait(FULL["gait_n"])
    gains = gait_designs(g, (design, "h2-box"))
    design = design if design in gains else "h2-box"
    K = jnp.asarray(gains[design])
    cfg = Wk.WalkConfig(n_per_step=nps, max_steps=N, method=WB.METHOD)  # as jaxacro_walk
    x0_all = jnp.asarray(
        SW.initial_states(g, MC.draw(max(sz["batches"]), seed, dq_span=MC_SPAN).delta_dq)
    )
    rows, ref = [], None
    for B in sz["batches"]:
        x0s = x0_all[:B]
        ref = WB.jaxacro_walk(g, K, x0s, math.inf, N)  # compile (and the results to check)
        dt = _best_time(lambda x0s=x0s: WB.jaxacro_walk(g, K, x0s, math.inf, N), sz["repeats"])
        rows.append({"batch": B, "traj_steps_per_s": B * N / dt})
    n1 = sz["n_single"]
    one = [Wk.walk(g, K, x0_all[i], None, cfg) for i in range(n1)]  # compile once, then check
    got_x = np.stack([np.asarray(r.x_plus) for r in one])
    got_s = np.array([int(r.steps_survived) for r in one])
    ref_x, ref_t = np.asarray(ref[0][:n1]), np.asarray(ref[1][:n1])
    # the starts that walk all N steps in the batch must walk them alike one at a time; a
    # failing start may fail a step apart (a borderline fall decided by rounding): counted
    ref_s = np.sum(np.isfinite(ref_t), axis=1)
    walks = ref_s == N
    if not (
        np.allclose(got_x[walks], ref_x[walks], rtol=0, atol=1e-9)
        and np.array_equal(got_s[walks], ref_s[walks])
    ):
        raise SolverError("walk and walk_batch disagree on the benchmark's starts")
    mismatch = int(np.sum(got_s != ref_s))

    def singles():  # one at a time: each call waits for the previous one's result
        return [
            jax.block_until_ready(Wk.walk(g, K, x0_all[i], None, cfg).x_plus) for i in range(n1)
        ]

    single = n1 * N / _best_time(singles, sz["repeats"])
    best = max(rows, key=lambda r: r["traj_steps_per_s"])
    how = f"T/{nps} RK4 steps" if WB.METHOD == "rk4" else "the DOP853 kernel"
    log(f"walking throughput ({design}, N = {N} steps, {how}, trajectory-steps/s):")
    log("| batch | trajectory-steps/s | × one at a time |")
    log("|---:|---:|---:|")
    for r in rows:
        log(
            f"| {r['batch']} | {r['traj_steps_per_s']:.0f} | {r['traj_steps_per_s'] / single:.0f} |"
        )
    log(f"| 1 (walk, Python loop over {n1}) | {single:.0f} | 1 |")
    rec = WB.walking_peers(g, np.asarray(K), quick, seed, log=log, with_peers=with_peers)
    return {
        **rec,
        "n_steps": N,
        "batch": best["batch"],
        "batched_traj_steps_per_s": best["traj_steps_per_s"],
        "single_traj_steps_per_s": single,
        "batched_over_single": best["traj_steps_per_s"] / single,
        "rows": rows,
        "design": design,
        "n_single": n1,
        "n_per_step": nps,
        "single_batch_steps_mismatch": mismatch,
    }


def _walk_label(rec: dict) -> str:
    """How the benchmarked walk integrates (``walk_bench.METHOD``)."""
    if rec.get("timing", {}).get("jaxacro_method", "rk4") == "rk4":
        return f"T/{rec['n_per_step']} RK4 steps"
    return "the DOP853 kernel (80 steps over 1.5 T)"


def append_throughput_markdown(rec: dict, path) -> None:
    """Appends the table of :func:`throughput` to a markdown report."""
    single = rec["single_traj_steps_per_s"]
    lines = [
        "",
        "## Many steps: the hybrid walking rollout",
        "",
        f"`walking.walk_batch` against `walking.walk` compiled once and called one start at a "
        f"time ({rec['n_single']} starts), design {rec['design']}, {rec['n_steps']} steps, "
        f"{_walk_label(rec)}, δ uniform in ±20%, unsaturated; same results checked.",
        "",
        "| batch | trajectory-steps/s | × one at a time |",
        "|---:|---:|---:|",
    ]
    lines += [
        f"| {r['batch']} | {r['traj_steps_per_s']:.0f} | {r['traj_steps_per_s'] / single:.1f} |"
        for r in rec["rows"]
    ]
    lines.append(f"| 1 (one at a time) | {single:.0f} | 1 |")
    if "peers" in rec:
        from experiments.common import walk_bench as WB

        lines += WB.markdown(rec)
    text = Path(path).read_text().rstrip("\n") + "\n" + "\n".join(lines) + "\n"
    cli.write_text(path, text)

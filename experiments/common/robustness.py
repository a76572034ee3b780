"""The walking robustness scorecard of SPEC §13 (docs/robustness.md §3): every gait design ×
every criterion × every level × the same seeded starts, walked N = 30 steps at ±10 Nm by the
disturbed hybrid walk (``jaxacro.sampled``).

Conventions (also written into robustness.json under ``conventions``):
  starts: x⁺₀ = (q*, dq*·(1 + δ)), δ uniform in ±``START_SPREAD`` (numpy default_rng(seed));
    the same starts for every design, criterion and level.
  success: N steps completed (then no flag tripped); on_cycle: success and
    ‖x⁺_N − x*‖₂ ≤ ``ON_CYCLE`` ‖x*‖₂.
  score: per criterion the mean success over its levels (an impossible walker's level is left
    out); overall the mean of the criterion scores.
  control rate f_c = ``RATE_HZ`` except in ``control_rate`` (whose level ∞ is the continuous
    walk, RK4 with ``N_PER_STEP`` steps per T); the JSON writes ∞ as the string "inf".
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import math
import os
import sys
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from experiments.common import cli  # noqa: E402
from experiments.common import walk as W  # noqa: E402
from jaxacro import designs as D  # noqa: E402
from jaxacro import distributed as dist  # noqa: E402
from jaxacro import lmi  # noqa: E402
from jaxacro.errors import InputError, LMIError  # noqa: E402
from jaxacro.walking import cycle as Cy  # noqa: E402
from jaxacro.walking import disturbances as Dist  # noqa: E402
from jaxacro.walking import gait as Gt  # noqa: E402
from jaxacro.walking import sampled as S  # noqa: E402
from jaxacro.walking import sweep as SW  # noqa: E402
from jaxacro.walking import tuning as RB  # noqa: E402
from jaxacro.walking.walker import Walker  # noqa: E402

U_MAX = 10.0  # Nm
N_STEPS = 30
START_SPREAD = 0.05
RATE_HZ = 1000.0
ON_CYCLE = 0.05
N_PER_STEP = 256  # RK4 steps per T of the continuous walk (f_c = ∞)
H_MAX = 1e-3  # longest RK4 step inside a hold interval [s]
CHUNK = 256  # rows per compiled batch
N_CASES = 6  # recorded runs per deterministic criterion and design
FULL = {"n_starts": 256, "n_steps": N_STEPS}
QUICK = {"n_starts": 16, "n_steps": 10}
QUICK_DESIGNS = ("h2-box", "h2-sampling")
# gains designed for the walking cycle (cycle.DESIGNS, docs/cycle.md §3, §7); scored with
# --design NAME (not in the default list: the 5-minute budget)
CYCLE_DESIGNS = Cy.DESIGNS
# gains tuned for the scorecard (--tune, docs/robustness.md §4)
TUNE_STARTS = ("box",)  # certified starts; "<start>-robust" tuned (docs/robustness.md §4)
TUNE_POLYTOPE = "hull"  # every iterate keeps the start's hull vertex LMIs (as docs/walking.md §10)
TUNE_MARGIN = 2e-3  # their decay rate γ [1/s]
TRAIN_SEED_OFFSET = 1000  # training level j draws with seed + TRAIN_SEED_OFFSET + j
VALID_SEED_OFFSET = 2000  # validation level j draws with seed + VALID_SEED_OFFSET + j
SEARCH_SEED_OFFSET = 3000  # the search's round r draws its targets with seed + offset + r
CHOICE_SEED_OFFSET = 4000  # choice level j (every scorecard level, choice_levels) likewise
Z_TOL = 0.5  # a kept gain may trail the reference by at most this many standard errors on any
# training criterion of the validation (gap_z): at 64 validation starts, 1 at the scorecard's 256
KEEP_MET = False  # True: search and descent never give up a criterion their incumbent meets
# search: per round, search_n log-normal targets around the incumbent with that round's spread;
# restarts: further searches from the start, each with its own schedule of spreads (round r draws
# the z of the first search's round r); the end point select_iterate prefers is kept (round K of
# docs/robustness.md §5.0: the narrow restart's end, near box, where velocity noise is kept)
TUNE = {
    "n_per_level": 4,
    "walk_steps": 30,
    "steps": 12,
    "lr": 0.02,
    "n_valid": 64,
    "search_n": 24,
    "search_spread": (0.15, 0.15, 0.1, 0.1, 0.05, 0.05, 0.03, 0.03),
    "restarts": ((0.05, 0.05, 0.03, 0.03),),
}
TUNE_QUICK = {
    "n_per_level": 2,
    "walk_steps": 4,
    "steps": 3,
    "lr": 0.02,
    "n_valid": 4,
    "search_n": 2,
    "search_spread": (0.15,),
    "restarts": ((0.05,),),
}
# the training levels (criterion, level, cases per level in units of n_per_level; 1 if left
# out): per criterion the levels where the certified starts begin to fail (docs/robustness.md
# §3, §5), so that the surrogate's gradient carries information. Where the first tuning fell
# behind an untuned design (velocity noise at 0.5 rad/s, backward pushes at 0.2–0.3 N s) the
# frontier levels have 2–3× the cases; terrain is left out: no gain walks on any H > 0 (every
# case is a first-step bad impact, a constant loss), docs/robustness.md §5.
TRAIN_LEVELS = (
    ("mismatch_m", -10),
    ("mismatch_m", 10),
    ("mismatch_m", 30),
    ("mismatch_m", 40),
    ("mismatch_l", -10),
    ("mismatch_l", 10),
    ("mismatch_b", 10),
    ("mismatch_b", 30),
    ("mismatch_b", 40),
    ("mismatch_b", 50),
    ("mismatch_I", -40),
    ("mismatch_I", 40),
    ("mismatch_mH", -40),
    ("mismatch_mH", -30),
    ("mismatch_mH", -10),
    ("mismatch_mH", 10),
    ("control_rate", 25.0),
    ("velocity_noise", 0.2, 2),
    ("velocity_noise", 0.5, 3),
    ("velocity_noise_filtered", 0.2, 2),
    ("velocity_noise_filtered", 0.5, 2),
    ("torque_noise", 2.0),
    ("torque_noise", 5.0),
    ("torque_response", 0.05),
    ("delay", 0.03),
    ("delay", 0.05),
    ("push_forward", 0.1),
    ("push_forward", 0.2),
    ("push_backward", -0.2, 3),
    ("push_backward", -0.3, 3),
    ("push_backward", -0.5),
)
_PCT = [-50, -40, -30, -20, -10, 0, 10, 20, 30, 40, 50]
_MISMATCH = {"m": "m", "l": "l", "b": "b", "I": "I_c", "mH": "m_H"}


@dataclasses.dataclass(frozen=True)
class Criterion:
    """One criterion of SPEC §13: its levels, unit, one-line definition and kind."""

    levels: tuple
    unit: str
    definition: str
    kind: str  # mismatch, rate, vnoise, vnoise_f, tnoise, response, delay, push, terrain
    deterministic: bool = True


def _criteria() -> dict:
    c = {}
    for key, field in _MISMATCH.items():
        c[f"mismatch_{key}"] = Criterion(
            tuple(_PCT),
            "%",
            f"plant-only {field} × (1 + p/100), the controller keeps the nominal model",
            "mismatch",
        )
    c["control_rate"] = Criterion(
        (math.inf, 2000.0, 1000.0, 500.0, 250.0, 100.0, 50.0, 25.0),
        "Hz",
        "state sampled at t = k/f_c of each step's clock, torque held (ZOH); inf: continuous",
        "rate",
    )
    vn = (0.0, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0)
    c["velocity_noise"] = Criterion(
        vn, "rad/s", "the controller sees dq + n, n ~ N(0, σ²I) per sample", "vnoise", False
    )
    c["velocity_noise_filtered"] = Criterion(
        vn,
        "rad/s",
        f"as velocity_noise, through a first-order low-pass of cutoff "
        f"{Dist.FILTER_CUTOFF_HZ:g} Hz (reset at each impact)",
        "vnoise_f",
        False,
    )
    c["torque_noise"] = Criterion(
        (0.0, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0),
        "Nm",
        "applied τ = sat(τ_cmd) + n, n ~ N(0, σ²) per sample",
        "tnoise",
        False,
    )
    c["torque_response"] = Criterion(
        (0.05, 0.1, 0.2, 0.4, 0.6, 0.8, 1.0, 1.2, 1.5, 1.8),
        "1",
        "τ_k = τ_{k−1} + k_resp (τ_cmd,k − τ_{k−1}) per sample, τ_{−1} = τ_ref(0)",
        "response",
    )
    c["delay"] = Criterion(
        (0.0, 0.001, 0.002, 0.005, 0.01, 0.02, 0.03, 0.05),
        "s",
        "applied τ = the command of round(d f_c) samples earlier (τ_ref(t) before the start)",
        "delay",
    )
    pushes = (0.0, 0.05, 0.1, 0.2, 0.3, 0.5)
    for name, sign in (("push_forward", 1.0), ("push_backward", -1.0)):
        c[name] = Criterion(
            tuple(sign * p for p in pushes),
            "N s",
            f"horizontal impulse P on the hip at push_time ~ U(0.1 T, 0.9 T) of step "
            f"{Dist.PUSH_STEP}: Δq̇ = D⁻¹ J_hipᵀ (P, 0)",
            "push",
        )
    c["terrain"] = Criterion(
        (0.0, 0.002, 0.005, 0.01, 0.015, 0.02, 0.03, 0.04),
        "m",
        "footfall k at height h_k ~ U(−H, H) relative to the stance foot; guard at h_k",
        "terrain",
    )
    return c


CRITERIA = _criteria()


def _progress(msg: str) -> None:
    if dist.is_main_process():
        print(msg, file=sys.stderr, flush=True)


def level_json(v):
    """A level as JSON: ∞ as the string "inf"."""
    return "inf" if math.isinf(v) else v


def starts(g, n: int, seed: int) -> np.ndarray:
    """x⁺₀ = (q*, dq*·(1 + δ)), δ uniform in ±START_SPREAD, shape (n, 4)."""
    delta = np.random.default_rng(seed).uniform(-START_SPREAD, START_SPREAD, (n, 2))
    return SW.initial_states(g, delta)


def _plant(w: Walker, crit: str, level: float) -> Walker | None:
    """The plant of a mismatch level, None if the walker is impossible."""
    field = _MISMATCH[crit.split("_", 1)[1]]
    try:
        return w.replace(**{field: getattr(w, field) * (1 + level / 100)})
    except InputError:
        return None


def disturbance_rows(g, crit: str, level: float, n: int, seed: int, n_steps: int):
    """(cfg kind, per-row numbers {field: array (n, …)}) of one criterion level, or None for an
    impossible walker. Rows are starts 0 … n−1 (their draws: ``disturbances``)."""
    c = CRITERIA[crit]
    w = g.walker
    plant = w
    rate, k_resp, delay, vs, va, ts = RATE_HZ, 1.0, 0, 0.0, 1.0, 0.0
    push_step, push_time, push_p = 0, np.zeros(n), 0.0
    terrain = np.zeros((n, n_steps))
    group = "base"
    if c.kind == "mismatch":
        plant = _plant(w, crit, level)
        if plant is None:
            return None
    elif c.kind == "rate":
        rate = level
        group = "continuous" if math.isinf(level) else "base"
    elif c.kind in ("vnoise", "vnoise_f"):
        vs, group = level, "noise"
        va = Dist.filter_coefficient(RATE_HZ) if c.kind == "vnoise_f" else 1.0
    elif c.kind == "tnoise":
        ts, group = level, "noise"
    elif c.kind == "response":
        k_resp = level
    elif c.kind == "delay":
        delay, group = Dist.delay_samples(level, RATE_HZ), "delay"
    elif c.kind == "push":
        push_step, push_p = Dist.PUSH_STEP, level
        push_time = Dist.draw_push_times(seed, n, float(g.T))
    elif c.kind == "terrain":
        terrain = Dist.draw_terrain(seed, n, n_steps, level)
    full = np.full
    rows = {
        **{f: full(n, float(getattr(plant, f))) for f in ("m", "l", "b", "I_c", "m_H", "g")},
        "rate_hz": full(n, rate if math.isfinite(rate) else RATE_HZ),
        "k_resp": full(n, k_resp),
        "delay": full(n, delay, dtype=np.int32),
        "velocity_sigma": full(n, vs),
        "velocity_alpha": full(n, va),
        "torque_sigma": full(n, ts),
        "push_step": full(n, push_step, dtype=np.int32),
        "push_time": np.asarray(push_time, float),
        "push_impulse": full(n, push_p),
        "terrain": terrain,
        "key": np.asarray(jax.vmap(lambda i: Dist.trajectory_key(seed, i))(jnp.arange(n))),
    }
    return group, rows


def _disturbance(rows: dict) -> Dist.Disturbance:
    plant = Walker(**{f: jnp.asarray(rows[f]) for f in ("m", "l", "b", "I_c", "m_H", "g")})
    return Dist.Disturbance(
        plant=plant, **{f: jnp.asarray(rows[f]) for f in Dist.Disturbance._fields if f != "plant"}
    )


def config(group: str, n_steps: int) -> S.SampledConfig:
    """The static config of a row group (one compiled kernel each): base, noise, delay,
    continuous, or all (noise and the delay line: --quick, fewer compilations; σ = 0 and
    delay 0 give the same walks bit for bit)."""
    delay_max = Dist.delay_samples(max(CRITERIA["delay"].levels), RATE_HZ)
    return S.SampledConfig(
        max_steps=n_steps,
        h_max=H_MAX,
        continuous=group == "continuous",
        n_per_step=N_PER_STEP,
        noise=group in ("noise", "all"),
        delay_max=delay_max if group in ("delay", "all") else 0,
    )


def _run_chunk(g, Ks, x0s, rows: dict, cfg: S.SampledConfig, step_min: float, lo: int) -> dict:
    """The walks of rows lo … lo + CHUNK − 1 (padded with row n − 1 past the end, so that every
    chunk has the compiled shape), trimmed to the real rows."""
    n = x0s.shape[0]
    idx = np.minimum(np.arange(lo, lo + CHUNK), n - 1)
    d = _disturbance({k: v[idx] for k, v in rows.items()})
    K, x = jnp.asarray(Ks[idx]), jnp.asarray(x0s[idx])
    r = S.walk_sampled_batch(g, K, x, d, U_MAX, step_min, cfg)
    m = min(CHUNK, n - lo)
    return {
        "steps_survived": np.asarray(r.steps_survived)[:m],
        "x_final": np.asarray(r.x_plus)[:m, -1],
        "push_applied": np.asarray(r.push_applied)[:m],
        "flags": np.stack([np.asarray(f) for f in r.flags], axis=1)[:m],
    }


def run_rows(g, Ks, x0s, rows: dict, cfg: S.SampledConfig, step_min: float) -> dict:
    """The disturbed walks of all rows (chunks of CHUNK, the last one padded): numpy arrays
    steps_survived (n,), x_final (n, 4), push_applied (n,), flags (n, 5)."""
    return run_jobs(g, [(Ks, x0s, rows, cfg)], step_min, workers=1)[0]


def workers() -> int:
    """Threads that walk the chunks: the CPUs this process may use, shared by the processes of
    a ``--processes`` run (at least 1)."""
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, (cpus or 1) // dist.process_count())


def run_jobs(g, jobs, step_min: float, workers: int = 1) -> list:
    """``run_rows`` of every job (Ks, x0s, rows, cfg), their chunks walked by ``workers``
    threads (XLA runs a compiled walk without the GIL: one chunk per core). Each cfg compiles
    once: the first chunk of every job is queued first, and a later chunk of the same cfg waits
    until that one has run. The same compiled walks on the same rows as one thread: the same
    numbers."""
    tasks, first = [], {}
    for j, (Ks, x0s, rows, cfg) in enumerate(jobs):
        los = list(range(0, x0s.shape[0], CHUNK))
        first.setdefault(cfg, (j, los[0]))
        tasks += [(j, lo) for lo in los]
    tasks.sort(key=lambda t: first[jobs[t[0]][3]] != t)  # the first chunks first (stable)
    ready = {cfg: threading.Event() for cfg in first}

    def walk(task):
        j, lo = task
        Ks, x0s, rows, cfg = jobs[j]
        if first[cfg] != task:
            ready[cfg].wait()
        try:
            return _run_chunk(g, Ks, x0s, rows, cfg, step_min, lo)
        finally:
            if first[cfg] == task:
                ready[cfg].set()

    with concurrent.futures.ThreadPoolExecutor(max(1, workers)) as pool:
        done = dict(zip(tasks, pool.map(walk, tasks), strict=True))
    out = []
    for j, (_, x0s, _, _) in enumerate(jobs):
        parts = [done[(j, lo)] for lo in range(0, x0s.shape[0], CHUNK)]
        out.append({k: np.concatenate([p[k] for p in parts]) for k in parts[0]})
    return out


def check_design(name: str) -> None:
    """InputError unless ``name`` is a registry design or one of CYCLE_DESIGNS."""
    if name not in CYCLE_DESIGNS:
        D.get(name)


def cycle_design(g, name: str) -> dict | None:
    """The design record of a cycle-designed gain (CYCLE_DESIGNS: ``cycle.build_cycle`` from
    its start's gain on the gait, at ±U_MAX), None if it is not certified."""
    start, evaluations = CYCLE_DESIGNS[name]
    b = W.gait_builds(g, [start]).get(start)
    if b is None:
        return None
    c = Cy.build_cycle(g, U_MAX, np.asarray(b.K, float), name=name, evaluations=evaluations)
    if not c.certified:
        return None
    return {
        "K": np.asarray(c.K, float),
        "tuned": False,
        "certificate": f"the cycle LMIs (docs/cycle.md) from {start}, {evaluations} P-steps: "
        f"δ-box radius {c.radius_delta:.3g}, λ {c.lam:g} stated, ρ {c.rho:.3g} "
        "(first-order, SPEC §14)",
    }


def designs_of(g, names, tuned: dict | None = None) -> dict:
    """name → {K, tuned, certificate}: the registry's designs with a gain on the gait and the
    cycle-designed gains of CYCLE_DESIGNS (``names``, in their order), and the tuned gains given
    (name → (K, start design))."""
    builds = W.gait_builds(g, [n for n in names if n not in CYCLE_DESIGNS])
    out = {}
    for name in names:
        if name in CYCLE_DESIGNS:
            made = cycle_design(g, name)
            if made is not None:
                out[name] = made
            continue
        if name not in builds:
            continue
        b = builds[name]
        margin = "" if b.certificate is None else f", margin {float(b.certificate.margin):.3g}"
        out[name] = {
            "K": np.asarray(b.K, float),
            "tuned": False,
            "certificate": f"{b.design.summary}: the {b.design.polytope} vertex LMIs of the "
            f"error dynamics along the gait's μ(t){margin} (first-order, SPEC §14)",
        }
    for name, (K, start, *cert) in (tuned or {}).items():
        poly = D.get(start).polytope if start in D.names() else "hull"
        out[name] = {
            "K": np.asarray(K, float),
            "tuned": True,
            "start": start,
            "certificate": cert[0]
            if cert
            else f"the {poly} LMIs of its start {start} (every iterate projected; "
            "first-order, SPEC §14)",
        }
    return out


def tuned_from(path) -> dict:
    """Tuned walking gains from a refine.json (its ``walking.starts``): "tuned-<start>" →
    (K, start)."""
    import json

    doc = json.loads(Path(path).read_text())
    starts_ = doc.get("walking", {}).get("starts", {})
    if not starts_:
        raise InputError(
            f"--tuned {path}: no walking.starts in it (a refine.json of "
            "experiments.refine --objective walking)"
        )
    return {f"tuned-{k}": (np.asarray(v["tuned"]["K"], float), k) for k, v in starts_.items()}


def training_seeds(seed: int) -> list:
    """The seeds of the training levels: seed + TRAIN_SEED_OFFSET + j, j over TRAIN_LEVELS
    (never the scorecard's ``seed``: the tuned gains are evaluated on held-out draws)."""
    return [seed + TRAIN_SEED_OFFSET + j for j in range(len(TRAIN_LEVELS))]


def training_cases(g, seed: int, n_per_level: int, walk_steps: int, step_min: float):
    """(:class:`walking.tuning.Cases`, :class:`walking.tuning.RobustLossConfig`): for every
    training level j of TRAIN_LEVELS, n_per_level starts (times the level's multiplier, its third
    entry) and their disturbances drawn with
    ``training_seeds(seed)[j]`` (the scorecard's draws with another seed), walked walk_steps
    steps by one compiled config (noise and the delay line). Each case's ``group`` is the
    index of its criterion in ``train_criteria()`` (the per-criterion guard; its ``ref`` is
    set by ``walking.tuning.guard_reference``)."""
    crits = train_criteria()
    x0s, rows, group = [], [], []
    for (crit, level, *mult), s in zip(TRAIN_LEVELS, training_seeds(seed), strict=True):
        n = n_per_level * (mult[0] if mult else 1)
        made = disturbance_rows(g, crit, level, n, s, walk_steps)
        if made is None:
            raise InputError(f"training level {crit} = {level}: an impossible walker")
        x0s.append(starts(g, n, s))
        rows.append(made[1])
        group.append(np.full(n, crits.index(crit), np.int32))
    cat = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
    loss_cfg = RB.RobustLossConfig(
        walk=config("all", walk_steps), u_max=U_MAX, step_min=step_min, on_cycle=ON_CYCLE
    )
    cases = RB.Cases(
        jnp.asarray(np.concatenate(x0s)), _disturbance(cat), jnp.asarray(np.concatenate(group))
    )
    return cases, loss_cfg


def train_criteria() -> list:
    """The criteria of TRAIN_LEVELS, in order of first appearance (the guard's groups)."""
    return list(dict.fromkeys(c for c, *_ in TRAIN_LEVELS))


def validation_seeds(seed: int) -> list:
    """The seeds of the validation levels: seed + VALID_SEED_OFFSET + j, j over TRAIN_LEVELS
    (neither the scorecard's nor the training's)."""
    return [seed + VALID_SEED_OFFSET + j for j in range(len(TRAIN_LEVELS))]


def validation_levels(seed: int, n_valid: int) -> list:
    """The validation draws: (criterion, level, seed, starts) per level of TRAIN_LEVELS, its
    starts n_valid times the level's multiplier (as in training: the frontier levels measured
    more finely)."""
    return [
        (c, v, s, n_valid * (m[0] if m else 1))
        for (c, v, *m), s in zip(TRAIN_LEVELS, validation_seeds(seed), strict=True)
    ]


def choice_levels(seed: int, n_valid: int) -> list:
    """The draws that choose the reference design per criterion (``reference_design``): every
    scorecard level of every criterion of ``train_criteria()`` (criterion, level, seed, n_valid),
    seed + CHOICE_SEED_OFFSET + j (neither the scorecard's, the training's nor the validation's).
    The criterion is judged on all its levels, not only the training's frontier."""
    levels = [(c, v) for c in train_criteria() for v in CRITERIA[c].levels]
    return [(c, v, seed + CHOICE_SEED_OFFSET + j, n_valid) for j, (c, v) in enumerate(levels)]


def level_counts(levels) -> np.ndarray:
    """The starts of each level of ``validation_levels`` or ``choice_levels`` (L,)."""
    return np.array([n for *_, n in levels])


def validate(g, Ks, levels, n_steps: int, step_min: float, quick: bool):
    """Success of each gain of Ks (m, 4) on the draws ``levels`` ((criterion, level, seed,
    starts) each, ``validation_levels`` or ``choice_levels``): that many starts and
    disturbances of its seed per level, walked n_steps steps as the scorecard walks them (its
    compiled configs). Returns (m, L), L over levels (per criterion: ``criterion_means``)."""
    Ks = np.asarray(Ks, float)
    m = Ks.shape[0]
    drawn, groups = [], {}
    for crit, level, s, n in levels:
        group, rows = disturbance_rows(g, crit, level, n, s, n_steps)
        group = "all" if quick and group != "continuous" else group
        groups.setdefault(group, []).append(len(drawn))
        drawn.append((starts(g, n, s), rows))
    jobs, order = [], []
    for group, ids in groups.items():
        rows = {
            k: np.concatenate(
                [np.tile(drawn[j][1][k], (m,) + (1,) * (drawn[j][1][k].ndim - 1)) for j in ids]
            )
            for k in drawn[ids[0]][1]
        }
        X = np.concatenate([np.tile(drawn[j][0], (m, 1)) for j in ids])
        KK = np.concatenate([np.repeat(Ks, len(drawn[j][0]), axis=0) for j in ids])
        jobs.append((KK, X, rows, config(group, n_steps)))
        order.append(ids)
    per_level = np.zeros((m, len(drawn)))
    for ids, res in zip(order, run_jobs(g, jobs, step_min, workers()), strict=True):
        ok = res["steps_survived"] == n_steps
        at = np.cumsum([0] + [m * len(drawn[j][0]) for j in ids])
        for k, j in enumerate(ids):
            per_level[:, j] = ok[at[k] : at[k + 1]].reshape(m, -1).mean(axis=1)
    return per_level


def reference_design(val_choice, levels) -> np.ndarray:
    """Per criterion of ``train_criteria()`` the index of the design (row of val_choice (d, L),
    the successes on ``levels``, ``choice_levels``) with the highest mean success over that
    criterion's levels, i.e. the highest score on those draws (C,)."""
    return np.argmax(criterion_means(val_choice, levels), axis=0)


def _level_index(levels=None) -> list:
    """Per criterion of ``train_criteria()``, the indices of its levels in ``levels``
    ((criterion, …) entries: ``validation_levels``, ``choice_levels``; None: TRAIN_LEVELS)."""
    levels = TRAIN_LEVELS if levels is None else levels
    return [[j for j, (c, *_) in enumerate(levels) if c == crit] for crit in train_criteria()]


def criterion_means(val, levels=None) -> np.ndarray:
    """Per training criterion the mean success over its levels in ``levels`` (None:
    TRAIN_LEVELS): (…, L) → (…, C)."""
    val = np.asarray(val, float)
    return np.stack([val[..., ix].mean(axis=-1) for ix in _level_index(levels)], axis=-1)


def reference_levels(val_ref, best=None) -> tuple:
    """The reference of the tuning from the registry designs' validation (d, L): per training
    criterion the levels of design ``best[c]`` (``reference_design``; None: the design with the
    highest mean success on the criterion's validation levels). Returns ((L,), best (C,))."""
    val_ref = np.asarray(val_ref, float)
    if best is None:
        best = np.argmax(criterion_means(val_ref), axis=0)
    ref = np.empty(val_ref.shape[1])
    for ix, d in zip(_level_index(), best, strict=True):
        ref[ix] = val_ref[d, ix]
    return ref, best


def gap_z(val, ref, n) -> np.ndarray:
    """How far each row of validation successes val (m, L) trails ref (L,), per training
    criterion in standard errors: z_c = Σ_{l∈c} (r_l − s_l) / √(Σ_{l∈c} (v(r_l) + v(s_l)) / n_l),
    v(p) = p(1 − p) with p clipped to [1/(2n_l), 1 − 1/(2n_l)] (two independent binomial
    fractions of n_l starts each, n scalar or per level (L,); docs/robustness.md §4). The
    scorecard's test "behind beyond sampling error" is z_c > 2 with the same sum over the levels
    and one n (its 1/L factors cancel). (m, C)."""
    val, ref = np.atleast_2d(np.asarray(val, float)), np.asarray(ref, float)
    n = np.broadcast_to(np.asarray(n, float), ref.shape)
    p, r = np.clip(val, 0.5 / n, 1 - 0.5 / n), np.clip(ref, 0.5 / n, 1 - 0.5 / n)
    var = (p * (1 - p) + r * (1 - r)) / n  # (m, L)
    out = []
    for ix in _level_index():
        gap = np.sum(ref[ix] - val[:, ix], axis=1)
        out.append(gap / np.sqrt(np.sum(var[:, ix], axis=1)))
    return np.stack(out, axis=1)


def select_iterate(val, n, ref=None, z_tol: float = Z_TOL, keep_met: bool = False) -> int:
    """The gain to keep from validation successes val (m, L) of n starts per level, row 0 the
    start (or incumbent): the highest mean success over the training criterion means
    (``criterion_means``) among the rows that trail ``ref`` (L,) by at most ``z_tol`` standard
    errors on every criterion (``gap_z``; ref: row 0 by default, so row 0 qualifies); when none
    does, the row with the smallest total shortfall Σ_c max(0, z_c − z_tol) (ties: the higher
    mean, then the earliest). With ``keep_met`` only the rows within z_tol on every criterion
    where row 0 is are candidates (a ratchet: no criterion met is given up for the others;
    row 0 always is one)."""
    val = np.asarray(val, float)
    beyond = _beyond(gap_z(val, val[0] if ref is None else ref, n), z_tol)
    short = np.sum(beyond, axis=-1)  # 0 where the row qualifies
    if keep_met:
        lost = (beyond[0] == 0) & (beyond > 0)  # met by row 0, not by the row
        short = np.where(np.any(lost, axis=1), np.inf, short)
    return int(np.lexsort((-criterion_means(val).mean(axis=1), short))[0])


def _beyond(z, z_tol: float) -> np.ndarray:
    """max(0, z − z_tol) per entry (0 within the tolerance, rounding slack 1e-9)."""
    return np.maximum(z - z_tol - 1e-9, 0.0)


def shortfall(val, ref, n, z_tol: float = Z_TOL) -> np.ndarray:
    """Σ_c max(0, z_c − z_tol) per row of val (m, L), z from ``gap_z``: how far a gain's
    validation successes trail the reference beyond the tolerance, in standard errors, summed
    over the training criteria (m,)."""
    return np.sum(_beyond(gap_z(val, ref, n), z_tol), axis=-1)


def search_targets(K0, n: int, spread: float, seed: int) -> np.ndarray:
    """n targets K0 · exp(spread · z), z ~ N(0, I₄) from ``seed`` (each entry's sign kept): the
    candidates of one round of the search (docs/robustness.md §4), shape (n, 4)."""
    z = np.random.default_rng(seed).standard_normal((n, 4))
    return np.asarray(K0, float)[None] * np.exp(spread * z)


def search(cset, K0, Q0, val0, seed: int, size: dict, score, ref, n, log=_progress, label="search"):
    """The certified random search that precedes the descent (docs/robustness.md §4): for each
    spread of size["search_spread"], size["search_n"] targets around the incumbent
    (``search_targets``, seed + SEARCH_SEED_OFFSET + round), each projected by ``cset`` (the
    start's vertex LMIs) and kept only if it meets them with their decay rate and
    ``cset.certify`` accepts it; the candidates' validation successes ``score(Ks)`` (m, L) and
    the incumbent's ``val0`` (per level, n starts, scalar or (L,)) go to ``select_iterate``
    against ``ref`` (L,) (None: the incumbent), with ``KEEP_MET``; ``label`` names it in the log.
    Returns ((K, Q, validation row) of the final incumbent, the rounds' records)."""
    K, Q, v = np.asarray(K0, float), np.asarray(Q0, float), np.asarray(val0, float)
    rounds = []
    for r, spread in enumerate(size["search_spread"]):
        targets = search_targets(K, size["search_n"], spread, seed + SEARCH_SEED_OFFSET + r)
        made = []
        for t in targets:
            try:
                p = cset.project(t)
            except LMIError:
                continue
            # the vertex LMIs with their decay rate γ (lmi_slack ≥ 0, as the descent's start
            # must) and the independent check
            ok = np.all(np.isfinite(p.K)) and cset.lmi_slack(p.K, p.Q) >= 0
            if ok and cset.certify(p.K, p.Q).certified:
                made.append((np.asarray(p.K, float), np.asarray(p.Q, float)))
        val = np.concatenate([v[None], score([k for k, _ in made])]) if made else v[None]
        i = select_iterate(val, n, ref, keep_met=KEEP_MET)
        if i > 0:
            K, Q = made[i - 1]
        short = float(shortfall(val[i], val[0] if ref is None else ref, n)[0])
        v = val[i]
        log(
            f"[robustness] {label} round {r} (spread {spread:g}): {len(made)} of "
            f"{len(targets)} targets certified, kept {i} (validation mean "
            f"{criterion_means(v).mean():.3f}, shortfall {short:.2f} SE)"
        )
        rounds.append(
            {
                "spread": spread,
                "seed": seed + SEARCH_SEED_OFFSET + r,
                "targets": targets.tolist(),
                "K": [k.tolist() for k, _ in made],
                "validation": val.tolist(),
                "kept": i,
            }
        )
    return (K, Q, v), rounds


def tune_designs(g, seed: int, quick: bool, step_min: float, log=_progress):
    """The gains tuned for the scorecard from each of TUNE_STARTS with a gain on the gait
    (docs/robustness.md §4): ({"<start>-robust": (K, start, certificate)}, the record stored
    under robustness.json's ``tuning``). Every candidate and iterate keeps the start's
    TUNE_POLYTOPE vertex LMIs (``lmi.Projector``). The reference is, per criterion, the
    validation levels of the registry design with the best score on every level of it
    (``reference_design`` on ``choice_levels``; the starts only under ``quick``); a certified
    random search (``search``) moves the start towards it (once with the schedule
    search_spread, once more from the start per schedule of ``restarts``; the end point that
    ``select_iterate`` prefers is kept), the descent (``walking.tuning.tune``,
    its loss guarded per criterion against the search's gain, ``walking.tuning.guard_reference``)
    goes on from there, and the iterate kept is ``select_iterate``'s against the reference,
    re-checked by ``lmi.certify``."""
    t_all = time.perf_counter()
    size = TUNE_QUICK if quick else TUNE
    # the reference designs, the starts among them (one build, one validation of each)
    refs = W.gait_builds(g, dict.fromkeys((*TUNE_STARTS, *(() if quick else D.names()))))
    builds = {s: refs[s] for s in TUNE_STARTS if s in refs}
    _, mu = Gt.mu_samples(g, W.GAIT_N_MU)
    poly = D.polytope(TUNE_POLYTOPE, mu)
    cases, loss_cfg = training_cases(g, seed, size["n_per_level"], size["walk_steps"], step_min)
    cfg = RB.TUNE._replace(steps=size["steps"], lr=size["lr"])
    n_eval = (QUICK if quick else FULL)["n_steps"]

    levels = validation_levels(seed, size["n_valid"])
    n_val = level_counts(levels)

    def score(Ks):
        return validate(g, Ks, levels, n_eval, step_min, quick)

    t_ref = time.perf_counter()
    choice = choice_levels(seed, size["n_valid"])
    # the registry designs on the validation and the choice draws, one batch per compiled group
    both = validate(g, [b.K for b in refs.values()], levels + choice, n_eval, step_min, quick)
    val_ref, val_choice = both[:, : len(levels)], both[:, len(levels) :]
    val_of = dict(zip(refs, val_ref))
    best, best_of = reference_levels(val_ref, reference_design(val_choice, choice))
    t_ref = time.perf_counter() - t_ref
    log(
        f"[robustness] reference: {len(refs)} designs validated on {len(val_ref[0])} training "
        f"and {len(choice)} choice levels, {t_ref:.0f} s"
    )
    tuned, runs = {}, {}
    for start, b in builds.items():
        cset = lmi.Projector(poly.vertices, b.result.Q, b.result.Y, margin=TUNE_MARGIN, samples=mu)
        t_search = time.perf_counter()
        ends, searches = [], []
        for k, spreads in enumerate((size["search_spread"], *size["restarts"])):
            end, rounds = search(
                cset,
                b.K,
                b.result.Q,
                val_of[start],
                seed,
                dict(size, search_spread=spreads),
                score,
                best,
                n_val,
                log,
                f"restart {k}" if k else "search",
            )
            ends.append(end)
            searches.append(rounds)
        kept = select_iterate(np.stack([v for *_, v in ends]), n_val, best)
        K_s, Q_s, _ = ends[kept]
        if len(ends) > 1:
            log(f"[robustness] search {kept} of {len(ends)} kept (0: the first, 1…: the restarts)")
        t_search = time.perf_counter() - t_search
        log(f"[robustness] tuning {start} on {cases.x0s.shape[0]} training cases")
        guarded = RB.guard_reference(K_s, g, cases, loss_cfg)
        res = RB.tune(g, (Q_s, K_s @ Q_s), guarded, cset, loss_cfg, cfg, log=log)
        t_val = time.perf_counter()
        val = score([h.K for h in res.history])
        it = select_iterate(val, n_val, best, keep_met=KEEP_MET)
        K_sel, Q_sel = np.asarray(res.history[it].K), np.asarray(res.history[it].Q)
        log(
            f"[robustness] {start}: kept iterate {it} (validation mean success "
            f"{criterion_means(val[it]).mean():.3f}, search "
            f"{criterion_means(val[0]).mean():.3f}; lowest training loss: "
            f"{res.best_it}), {time.perf_counter() - t_val:.0f} s"
        )
        check = lmi.certify(K_sel, poly.vertices, mu, Q=Q_sel)
        if not check.certified:
            raise InputError(f"the tuned gain of {start} fails lmi.certify ({check.margin:.3g})")
        name = f"{start}-robust"
        tuned[name] = (
            K_sel,
            start,
            f"the {poly.name} vertex LMIs of its start {start} on the gait's μ(t), decay rate "
            f"γ = {TUNE_MARGIN:g} 1/s, certificate margin {check.margin:.3g} (every candidate "
            "and iterate projected, refused unless lmi.certify accepts it; first-order, SPEC §14)",
        )
        runs[name] = {
            "start": start,
            "K_start": np.asarray(b.K, float).tolist(),
            "search": searches[0],
            "restarts": searches[1:],
            "search_kept": kept,
            "search_s": t_search,
            "K0": res.K0.tolist(),
            "K": K_sel.tolist(),
            "Q": Q_sel.tolist(),
            "best_it": res.best_it,
            "selected_it": it,
            "validation": val.tolist(),
            "guard_ref": np.asarray(guarded.ref).tolist(),
            "certified": bool(check.certified),
            "certificate_margin": float(check.margin),
            "start_certificate_margin": float(res.start_certificate.margin),
            "compile_s": res.compile_s,
            "history": [history_row(h) for h in res.history],
        }
    record = {
        "runs": runs,
        "polytope": {"name": poly.name, "n_vertices": poly.n_vertices},
        "margin": TUNE_MARGIN,
        "train_levels": [[c, level_json(v), *m] for c, v, *m in TRAIN_LEVELS],
        "train_seeds": training_seeds(seed),
        "train_criteria": train_criteria(),
        "validation_seeds": validation_seeds(seed),
        "validation_starts": n_val.tolist(),
        "validation_z_tol": Z_TOL,
        "keep_met": KEEP_MET,
        "reference": {
            "designs": list(refs),
            "validation": val_ref.tolist(),
            "best": best.tolist(),
            "best_design": {c: list(refs)[d] for c, d in zip(train_criteria(), best_of)},
            "choice_levels": [[c, level_json(v), s, n] for c, v, s, n in choice],
            "choice_validation": val_choice.tolist(),
        },
        "selection": "search candidates and descent iterates alike: the highest mean validation "
        "success over the training criteria among those that trail the reference (per criterion "
        "the validation levels of the reference design, best_design: the one with the highest "
        "mean success over every scorecard level of the criterion, choice_levels) by at most "
        "validation_z_tol standard errors on every criterion (z_c = sum over its levels of the "
        "gap / sqrt(sum of p(1-p) of both / n_l), n_l the level's validation_starts); when "
        "none does, the one with the "
        "smallest total shortfall sum_c max(0, z_c - validation_z_tol); with keep_met only "
        "rows within validation_z_tol wherever row 0 (the incumbent) is (validation, per "
        "training level (train_levels order): validation_starts (n_valid times the level's "
        "multiplier) starts of validation_seeds, n_steps "
        "steps as the scorecard)",
        "eval_seed": seed,
        "n_train": int(cases.x0s.shape[0]),
        **size,
        "loss": {k: v for k, v in loss_cfg._asdict().items() if k != "walk"},
        "objective": "mean over cases b and steps n <= walk_steps of phi_bn / p, phi_bn = p "
        "tanh(rho_bn / p) if step n completed else p, rho_bn = ||x+_bn - x*||^2 / (on_cycle "
        "||x*||)^2; plus w_tau smax(peak |tau| of the completed steps; temp) / tau_scale; plus "
        "w_guard sum_c max(0, F_c - F_c0), F_c the first term over criterion c's cases, F_c0 "
        "at the search's gain (guard_ref); forward-mode gradient; docs/robustness.md §4",
        "wall_s": time.perf_counter() - t_all,
    }
    return tuned, record


def history_row(h) -> dict:
    """One iterate of a tuning run in robustness.json (a ``refine.StepInfo`` whose aux is a
    ``walking.tuning.RobustAux``): it, loss, the loss's parts, K, Q, margin, grad_norm,
    accepted, sdp, step_s, project_s."""
    return {
        "it": h.it,
        "loss": h.loss,
        **h.aux._asdict(),
        "K": list(h.K),
        "Q": np.asarray(h.Q).tolist(),
        "margin": h.margin,
        "grad_norm": h.grad_norm,
        "accepted": h.accepted,
        "sdp": h.sdp,
        "step_s": h.step_s,
        "project_s": h.project_s,
    }


def score_se(by_criterion: dict, n: int) -> float:
    """Binomial standard error of the overall score: every level's success p̂ from n starts
    (variance p̂ (1 − p̂) / n), levels taken as independent, the score's weights 1 / (C L_c)."""
    var = 0.0
    for rec in by_criterion.values():
        ps = [p for p in rec["success"] if p is not None]
        var += sum(p * (1 - p) / n for p in ps) / len(ps) ** 2
    return float(np.sqrt(var) / len(by_criterion))


def _case_levels(levels) -> list:
    k = len(levels)
    return sorted(set(int(round(i)) for i in np.linspace(0, k - 1, min(N_CASES, k))))


def study(names=None, criteria=None, quick=False, seed=0, tuned=None, log=_progress, tune=False):
    """Runs the scorecard; returns the robustness.json record (module docstring). With
    ``tune``, the gains tuned from TUNE_STARTS (``tune_designs``, training seeds ≠ ``seed``) are
    added to the designs and the record gets ``tuning``."""
    t_all = time.perf_counter()
    size = QUICK if quick else FULL
    n, N = size["n_starts"], size["n_steps"]
    g = W.default_gait(W.FULL["gait_n"])
    step_min = float(0.1 * 2 * g.walker.l * np.sin(g.a))
    if names is None:
        names = QUICK_DESIGNS if quick else D.names()
    tuning = None
    if tune:
        made, tuning = tune_designs(g, seed, quick, step_min, log)
        tuned = {**(tuned or {}), **made}
    designs = designs_of(g, names, tuned)
    if not designs:
        raise InputError(f"none of {', '.join(names)} has a gain on the gait")
    crits = list(CRITERIA) if criteria is None else list(criteria)
    x0s = starts(g, n, seed)
    dn = list(designs)
    # every (criterion, level, design) block of n rows, grouped by compiled config
    blocks, groups = [], {}
    for crit in crits:
        for j, level in enumerate(CRITERIA[crit].levels):
            made = disturbance_rows(g, crit, level, n, seed, N)
            if made is None:
                blocks.append((crit, j, None, None, None))
                continue
            group, rows = made
            if quick and group != "continuous":
                group = "all"
            for i in range(len(dn)):
                blocks.append((crit, j, i, group, rows))
                groups.setdefault(group, []).append(len(blocks) - 1)
    results, jobs, sizes = {}, [], []
    for group, ids in groups.items():
        rows = {k: np.concatenate([blocks[b][4][k] for b in ids]) for k in blocks[ids[0]][4]}
        Ks = np.concatenate([np.tile(designs[dn[blocks[b][2]]]["K"], (n, 1)) for b in ids])
        X = np.tile(x0s, (len(ids), 1))
        r = dist.shard_rows(X.shape[0])  # this process's block of the group's rows
        jobs.append((Ks[r], X[r], {k: v[r] for k, v in rows.items()}, config(group, N)))
        sizes.append(X.shape[0])
    t0 = time.perf_counter()
    local = run_jobs(g, jobs, step_min, workers())
    t_run = time.perf_counter() - t0
    traj_steps = 0
    for (group, ids), size, loc in zip(groups.items(), sizes, local, strict=True):
        res = {k: dist.gather_rows(v, size) for k, v in loc.items()}
        traj_steps += int(np.sum(res["steps_survived"]))
        log(f"[robustness] {group}: {size} walks")
        for k, b in enumerate(ids):
            results[b] = {key: v[k * n : (k + 1) * n] for key, v in res.items()}
    log(f"[robustness] walked in {t_run:.1f} s ({workers()} threads)")
    x_star = np.asarray(g.x0)
    tol = ON_CYCLE * float(np.linalg.norm(x_star))
    out_designs = {
        name: {
            **{k: (v.tolist() if k == "K" else v) for k, v in designs[name].items()},
            "by_criterion": {},
        }
        for name in dn
    }
    cases = []
    for crit in crits:
        c = CRITERIA[crit]
        for i, name in enumerate(dn):
            succ, cyc, napp = [], [], []
            for j, _ in enumerate(c.levels):
                b = next(
                    k
                    for k, bl in enumerate(blocks)
                    if bl[0] == crit and bl[1] == j and (bl[2] == i or bl[2] is None)
                )
                if blocks[b][2] is None:
                    succ.append(None), cyc.append(None), napp.append(None)
                    continue
                r = results[b]
                ok = r["steps_survived"] == N
                err = np.linalg.norm(r["x_final"] - x_star, axis=1)
                succ.append(float(np.mean(ok)))
                cyc.append(float(np.mean(ok & (err <= tol))))
                napp.append(int(np.sum(~r["push_applied"])) if c.kind == "push" else None)
            valid = [s for s in succ if s is not None]
            rec = {"success": succ, "on_cycle": cyc, "score": float(np.mean(valid))}
            if c.kind == "push":
                rec["push_not_applied"] = napp
            out_designs[name]["by_criterion"][crit] = rec
            if c.deterministic:
                cases += _cases(g, crit, i, name, blocks, results, x0s, N)
    for name in dn:
        by = out_designs[name]["by_criterion"]
        out_designs[name]["score"] = float(np.mean([v["score"] for v in by.values()]))
        out_designs[name]["score_se"] = score_se(by, n)
    extra = {} if tuning is None else {"tuning": tuning}
    return {
        "u_max": U_MAX,
        "n_steps": N,
        "step_min": step_min,
        "n_starts": n,
        "gait": {
            "T": float(g.T),
            "x0": [float(v) for v in g.x0],
            "w_coeffs": [float(v) for v in g.w_coeffs],
            "walker": g.walker.to_dict(),
            "a": float(g.a),
        },
        "start_spread": START_SPREAD,
        "seed": seed,
        "control_rate_hz": RATE_HZ,
        "criteria": {
            k: {
                "levels": [level_json(v) for v in CRITERIA[k].levels],
                "unit": CRITERIA[k].unit,
                "definition": CRITERIA[k].definition,
            }
            for k in crits
        },
        "designs": out_designs,
        "cases": cases,
        "conventions": conventions(),
        "quick": quick,
        "traj_steps": traj_steps,
        "traj_steps_per_s": traj_steps / t_run if t_run else None,
        "wall_s": time.perf_counter() - t_all,
        **extra,
    }


def conventions() -> dict:
    """Where SPEC §13 is silent, what this study does (docs/robustness.md §1)."""
    return {
        "success": f"all n_steps completed; on_cycle: success and ||x+_N - x*||_2 <= "
        f"{ON_CYCLE} ||x*||_2",
        "score": "criterion: mean success over its levels (impossible walkers left out); "
        "overall: mean of the criterion scores",
        "sampling": "sample clock restarts at every impact; samples at t = k/f_c; hold "
        f"intervals integrated by RK4 with steps <= {H_MAX} s; guard located on the RK4 step's "
        "Hermite interpolant",
        "continuous": f"control_rate inf: the controller at every RK4 stage, {N_PER_STEP} RK4 "
        "steps per T",
        "velocity_filter": f"first-order low-pass y_k = y_(k-1) + a (y~_k - y_(k-1)), a = 1 - "
        f"exp(-2 pi f_cut / f_c), f_cut = {Dist.FILTER_CUTOFF_HZ:g} Hz; y_0 = first "
        "measurement of each step (reset at impacts)",
        "torque_response": "tau_r,-1 = tau_ref(0); carries across impacts",
        "delay": "round(d f_c) samples; before the run's start the delayed command is "
        "tau_ref(t_k) at the current sample time t_k; carries across impacts",
        "noise": "per sample, key fold_in(fold_in(fold_in(fold_in(PRNGKey(seed), start), 3), "
        "step), sample); float32 standard normals (n_v1, n_v2, n_tau) scaled by sigma",
        "push": f"step {Dist.PUSH_STEP} (from 1), push_time = T (0.1 + 0.8 u), u uniform from "
        "fold_in(fold_in(PRNGKey(seed), start), 1); not applied (and counted) when that step "
        "touches down first",
        "terrain": "h_k = H (2 u_k - 1), u from fold_in(fold_in(PRNGKey(seed), start), 2), "
        "terrain_heights[k] for the guard of step k+1",
        "mismatch": "plant only (dynamics, guard geometry, impact); step_min stays the nominal "
        "gait's",
    }


def _cases(g, crit, i, name, blocks, results, x0s, N) -> list:
    c = CRITERIA[crit]
    out = []
    for s, j in enumerate(_case_levels(c.levels)):
        b = next(
            k
            for k, bl in enumerate(blocks)
            if bl[0] == crit and bl[1] == j and (bl[2] == i or bl[2] is None)
        )
        if blocks[b][2] is None:
            continue
        rows, r = blocks[b][4], results[b]
        level = c.levels[j]
        rate = level if c.kind == "rate" else RATE_HZ
        out.append(
            {
                "design": name,
                "criterion": crit,
                "level": level_json(level),
                "x0": [float(v) for v in x0s[s]],
                "factor": 1 + level / 100 if c.kind == "mismatch" else 1.0,
                "plant": {f: float(rows[f][s]) for f in ("m", "l", "b", "I_c", "m_H", "g")},
                "rate_hz": level_json(rate),
                "k_resp": float(rows["k_resp"][s]),
                "delay_s": level if c.kind == "delay" else 0.0,
                "delay_samples": int(rows["delay"][s]),
                "push_step": int(rows["push_step"][s]),
                "push_time": float(rows["push_time"][s]),
                "push_impulse": float(rows["push_impulse"][s]),
                "push_applied": bool(r["push_applied"][s]),
                "terrain_heights": [float(v) for v in rows["terrain"][s]],
                "steps_survived": int(r["steps_survived"][s]),
                "success": bool(r["steps_survived"][s] == N),
            }
        )
    return out


# --------------------------------------------------------------------------------------------
# figures and the README section


def success_figure(rec: dict, path) -> None:
    """Success against level, one panel per criterion, one line per design."""
    crits = list(rec["criteria"])
    ncol = 4
    nrow = -(-len(crits) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4 * ncol, 2.8 * nrow), squeeze=False)
    for ax, crit in zip(axes.flat, crits):
        c = rec["criteria"][crit]
        x = np.arange(len(c["levels"]))
        for name, d in rec["designs"].items():
            y = [np.nan if v is None else v for v in d["by_criterion"][crit]["success"]]
            ax.plot(x, y, marker="o", ms=3, label=name, ls="--" if d["tuned"] else "-")
        ax.set_xticks(
            x,
            [f"{v:g}" if not isinstance(v, str) else "∞" for v in c["levels"]],
            fontsize=7,
            rotation=45,
        )
        ax.set(title=crit, xlabel=c["unit"], ylim=(-0.05, 1.05))
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(crits) :]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    fig.suptitle(
        f"success ({rec['n_steps']} steps, ±{rec['u_max']:g} Nm, {rec['n_starts']} "
        "starts) against level"
    )
    fig.tight_layout()
    cli.save_figure(fig, path, dpi=90)
    plt.close(fig)


def score_figure(rec: dict, path) -> None:
    """The scores as grouped bars: one group per criterion and the overall score."""
    crits = list(rec["criteria"]) + ["overall"]
    names = list(rec["designs"])
    fig, ax = plt.subplots(figsize=(max(8, 0.9 * len(crits) * max(1, len(names)) / 3), 4))
    w = 0.8 / len(names)
    for k, name in enumerate(names):
        d = rec["designs"][name]
        y = [d["by_criterion"][c]["score"] for c in crits[:-1]] + [d["score"]]
        ax.bar(np.arange(len(crits)) + k * w, y, w, label=name)
    ax.set_xticks(np.arange(len(crits)) + 0.4 - w / 2, crits, rotation=45, ha="right", fontsize=8)
    ax.set(ylabel="score (mean success over levels)", ylim=(0, 1.05))
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    cli.save_figure(fig, path, dpi=90)
    plt.close(fig)


def markdown(rec: dict) -> str:
    """The results-README section: scores per design and criterion."""
    crits = list(rec["criteria"])
    names = list(rec["designs"])
    lines = [
        "# Walking robustness scorecard (SPEC §13, docs/robustness.md)",
        "",
        f"{rec['n_starts']} starts (δ uniform in ±{100 * rec['start_spread']:g}%, seed "
        f"{rec['seed']}), {rec['n_steps']} steps, ±{rec['u_max']:g} Nm, sampled control at "
        f"{rec['control_rate_hz']:g} Hz (ZOH), one disturbance at a time. Score: mean success "
        "over a criterion's levels; overall: mean of the criterion scores. Figures: "
        "`robustness_success.png`, `robustness_scores.png`.",
        "",
        "| criterion | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for c in crits:
        row = [f"{rec['designs'][n]['by_criterion'][c]['score']:.3f}" for n in names]
        lines.append(f"| {c} | " + " | ".join(row) + " |")
    lines.append(
        "| **overall** | "
        + " | ".join(f"**{rec['designs'][n]['score']:.3f}**" for n in names)
        + " |"
    )
    best = max(names, key=lambda n: rec["designs"][n]["score"])
    lines += [
        "",
        f"Best overall: {best} ({rec['designs'][best]['score']:.3f}). "
        f"{rec['traj_steps']} trajectory-steps in {rec['wall_s']:.0f} s "
        f"({rec['traj_steps_per_s'] or 0:.0f} traj-steps/s while walking).",
        "",
    ]
    return "\n".join(lines + tuned_lines(rec)) + "\n"


def _crit_se(rec: dict, n: int) -> float:
    ps = [p for p in rec["success"] if p is not None]
    return float(np.sqrt(sum(p * (1 - p) / n for p in ps)) / len(ps))


def tuned_lines(rec: dict) -> list:
    """The README lines of the tuned designs: per tuned gain with its start among the designs,
    a table start vs tuned, every criterion side by side; and whether it is ahead of every
    untuned design on the overall score (with the binomial standard errors of ``score_se``)."""
    names, n = list(rec["designs"]), rec["n_starts"]
    des = rec["designs"]
    others = [o for o in names if not des[o]["tuned"]]
    lines = []
    for t in (t for t in names if des[t]["tuned"]):
        d, start = des[t], des[t].get("start")
        if start in des:
            s0 = des[start]
            lines += [
                f"### Certified start {start} vs tuned {t} (held-out seed {rec['seed']})",
                "",
                f"{t}: {d['certificate']}.",
                "",
                f"| criterion | {start} | {t} | Δ | ± (2 SE) |",
                "|---|---|---|---|---|",
            ]
            for c in rec["criteria"]:
                a, b = s0["by_criterion"][c], d["by_criterion"][c]
                se = np.hypot(_crit_se(a, n), _crit_se(b, n))
                lines.append(
                    f"| {c} | {a['score']:.3f} | {b['score']:.3f} | "
                    f"{b['score'] - a['score']:+.3f} | {2 * se:.3f} |"
                )
            se = np.hypot(s0["score_se"], d["score_se"])
            lines += [
                f"| **overall** | **{s0['score']:.3f}** | **{d['score']:.3f}** | "
                f"**{d['score'] - s0['score']:+.3f}** | {2 * se:.3f} |",
                "",
            ]
        if not others:
            continue
        best = max(others, key=lambda o: des[o]["score"])
        gap = d["score"] - des[best]["score"]
        se = float(np.hypot(d["score_se"], des[best]["score_se"]))
        behind = [
            c
            for c in rec["criteria"]
            if any(
                d["by_criterion"][c]["score"]
                < des[o]["by_criterion"][c]["score"]
                - 2
                * np.hypot(
                    _crit_se(d["by_criterion"][c], n), _crit_se(des[o]["by_criterion"][c], n)
                )
                for o in others
            )
        ]
        verdict = (
            f"ahead of every untuned design (Table 1-style) on the overall score, by {gap:+.3f}"
            if gap > 0
            else f"not ahead of every untuned design: {gap:+.3f} against the best"
        )
        lines += [
            f"- {t}: overall {d['score']:.3f} ± {d['score_se']:.3f} (binomial SE), {verdict} "
            f"(best untuned: {best}, {des[best]['score']:.3f} ± {des[best]['score_se']:.3f}; "
            f"the difference's SE {se:.3f}, {'beyond' if abs(gap) > 2 * se else 'within'} 2 SE)"
            f"; behind some untuned design beyond 2 SE on "
            f"{', '.join(behind) if behind else 'no criterion'}.",
            "",
        ]
    return lines


def write(out, names=None, criteria=None, quick=False, seed=0, tuned_path=None, tune=False):
    """Runs the study and writes DIR/robustness.json, robustness.md and the two figures."""
    tuned = tuned_from(tuned_path) if tuned_path else None
    rec = study(names, criteria, quick, seed, tuned, tune=tune)
    if not dist.is_main_process():
        return rec
    rec["processes"] = dist.process_count()
    out = Path(out)
    cli.write_json(out / "robustness.json", rec)
    success_figure(rec, out / "robustness_success.png")
    score_figure(rec, out / "robustness_scores.png")
    cli.write_text(out / "robustness.md", markdown(rec))
    _progress(f"wrote {out / 'robustness.json'}, robustness.md and 2 figures")
    return rec

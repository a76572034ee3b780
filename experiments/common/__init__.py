"""What the experiments share: design NAME → gain K (the registry ``jaxacro.designs``, cached in
DIR/gains.json), the reference, one simulation record, the success criteria and the lowest
workable saturation level (docs/method.md §6, §7, §10).

The studies behind the scripts live beside this module (``experiments.common.table1``,
``reference_step``, ``tracking``, ``saturation``, ``montecarlo``, ``refine``): every script is
argument parsing over them, and ``experiments.reproduce`` calls the same functions.

Success criterion (docs/method.md §7): ``jaxacro.rollout.tracks`` — a run *tracks* when no
flag tripped and ‖x(T) − x_ref(T)‖∞ ≤ ρ‖x(0) − x_ref(0)‖∞, ρ = ``rollout.RHO`` = 1.

The saturation study uses a second criterion, *saturation-tolerant*: no flag and
‖x_sat(T) − x_unsat(T)‖∞ ≤ TOL_SAT · ‖x(0) − x_ref(0)‖∞ (TOL_SAT = 0.1), i.e. the saturated
run nearly coincides with the unsaturated one — the property the paper reports for H2-sampling.
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from experiments.common import cli
from jaxacro import designs as D
from jaxacro import reference as R
from jaxacro import rollout as RO
from jaxacro.errors import PolytopeError
from jaxacro.model import Params
from jaxacro.walking import gait as G
from jaxacro.walking.walker import DEFAULT_WALKER, Walker

DESIGNS = D.PAPER_DESIGNS  # the paper's five, the default of every study
PAPER_UMAX = 10.0  # Nm, the paper's saturation level
PAPER_DELTA = (0.2, 0.2)  # dq(0) = dq_ref(0)·(1 + δ)
# The second test case: the 20% error on the swing-leg velocity dq2 alone (δ1 = 0). The paper
# does not print its δ; with δ1 ≠ 0 the error in σ (the angular momentum about the stance foot,
# which the hip torque reaches only through the chain ξ4 → ξ3 → ξ2) dominates.
SWING_DELTA = (0.0, 0.2)
SIM_N_STEPS = RO.SIMULATION.n_steps  # RK4 steps of the simulations written to JSON
RHO = RO.RHO
TOL_SAT = 0.1


def check_design(name: str) -> str:
    """NAME if the registry has it, else InputError naming the known designs."""
    return D.get(name).name


def parse_umax(text: str | None) -> float | None:
    """'none' → None; a positive number → float; anything else: ValueError."""
    if text is None or str(text).lower() == "none":
        return None
    try:
        u = float(text)
    except ValueError:
        raise ValueError(
            f"--u-max (--umax) must be a positive number or 'none', got {text!r}"
        ) from None
    if not (np.isfinite(u) and u > 0):
        raise ValueError(f"--u-max (--umax) must be a positive number or 'none', got {text!r}")
    return u


@functools.lru_cache(maxsize=4)
def _reference(params_items: tuple, a: float, T: float) -> R.Reference:
    return R.pseudo_passive_step(Params(**dict(params_items)), a, T)


def reference(params: Params, a: float = R.DEFAULT_A, T: float = R.DEFAULT_T) -> R.Reference:
    """The step (docs/method.md §3, §10) for these parameters, by default the paper's a and T
    (``pseudo_passive_step(params, a, T)``, solved once per process)."""
    return _reference(tuple(params.to_dict().items()), float(a), float(T))


def gains_from_table(table: dict) -> dict:
    """{NAME: {"K", "norm", "certified"}} of the paper's designs from a table1.json record."""
    return {n: _gain_entry(table["designs"][n]) for n in DESIGNS}


def _gain_entry(d: dict) -> dict:
    return {"K": d["K"], "norm": d["norm"], "certified": d["certified"]}


def _check_gains(designs) -> str | None:
    """Why a cached {NAME: {"K", "norm", "certified"}} is unusable (None if it is usable)."""
    if not isinstance(designs, dict):
        return "designs must be an object"
    for name, d in designs.items():
        if not isinstance(d, dict) or "K" not in d:
            return f"entry {name!r} has no K"
        K = d["K"]
        if K is None:
            continue
        ok = isinstance(K, list) and len(K) == 4
        if not (ok and all(isinstance(k, (int, float)) and np.isfinite(k) for k in K)):
            return f"K of {name} must be 4 finite numbers or null"
    return None


def write_gains(out: Path, params: Params, gains: dict) -> None:
    """DIR/gains.json: the gains, their parameters and a checksum (``cli.write_cache``)."""
    cli.write_cache(Path(out) / "gains.json", params, "designs", gains)


@functools.lru_cache(maxsize=8)
def _built(params_items: tuple, names: tuple) -> dict:
    mu = R.mu_samples(reference(Params(**dict(params_items))), D.N_SAMPLES)[1]
    out = {}
    for n in names:
        b = build_on(n, mu)  # shared with Table 1 and the refinement
        K = None if b.K is None else [float(k) for k in b.K]
        out[n] = {
            "K": K,
            "norm": None if K is None else float(np.linalg.norm(b.K)),
            "certified": bool(b.certificate is not None and b.certificate.certified),
        }
    return out


_SOLVED_GAITS: dict = {}  # (walker, a, T, degree, n_steps) → Gait
_BUILT_ON: dict = {}  # the bytes of μ samples → (the polytopes, name → Built or PolytopeError)


def solved_gait(
    walker: Walker = DEFAULT_WALKER,
    a: float = G.DEFAULT_GAIT_A,
    T: float = G.DEFAULT_GAIT_T,
    degree: int = 1,
    n_steps: int = 1024,
) -> G.Gait:
    """``jaxacro.gait.solve_gait(walker, a, T, degree, n_steps)``, solved once per process (the
    main job's stages share the walker's gait)."""
    key = (tuple(walker.to_dict().items()), float(a), float(T), int(degree), int(n_steps))
    if key not in _SOLVED_GAITS:
        _SOLVED_GAITS[key] = G.solve_gait(walker, a, T, degree=degree, n_steps=n_steps)
    return _SOLVED_GAITS[key]


def build_on(name: str, mu) -> D.Built:
    """``jaxacro.designs.build(name, mu)``, once per process for these exact μ samples (n, 3)
    (several stages of the main job build the designs on the gait's samples); the polytopes are
    shared between the designs. A PolytopeError is raised again on every call."""
    mu = np.asarray(mu, dtype=float)
    polys, built = _BUILT_ON.setdefault((mu.shape, mu.tobytes()), ({}, {}))
    if name not in built:
        try:
            built[name] = D.build(name, mu, polys)
        except PolytopeError as err:
            built[name] = err
    if isinstance(built[name], PolytopeError):
        raise PolytopeError(str(built[name]))
    return built[name]


def design_gains(params: Params, out: Path | None = None, names=DESIGNS) -> dict:
    """{NAME: {"K", "norm", "certified"}} of the registry's designs (default: the paper's five);
    reuses DIR/gains.json when it is intact (checksum, shapes), for these parameters and has every
    name, else solves the LMIs (``jaxacro.designs``) and updates it."""
    names = tuple(check_design(n) for n in names)
    cache = None if out is None else Path(out) / "gains.json"
    known = {}
    if cache is not None:
        known, why = cli.read_cache(cache, params, "designs", _check_gains)
        if known is None:
            known = {}
            if why != "absent":
                print(f"note: {cache}: {why}; recomputing the gains", file=sys.stderr, flush=True)
    missing = tuple(n for n in names if n not in known)
    if missing:
        known = known | _built(tuple(params.to_dict().items()), missing)
        if cache is not None:
            write_gains(cache.parent, params, known)
    return {n: known[n] for n in names}


def gain(params: Params, name: str, out: Path | None = None) -> np.ndarray:
    """K (4,) of design NAME (u = K e); InputError if unknown or if the design found no gain."""
    d = design_gains(params, out, (name,))[name]
    if d["K"] is None:
        raise ValueError(f"design {name} returned no gain at these parameters")
    return np.asarray(d["K"], dtype=float)


def simulate(params: Params, ref: R.Reference, K, delta, u_max, n_steps: int = SIM_N_STEPS):
    """The paper's case on the nominal model: RK4 with located saturation switches."""
    x0 = RO.initial_state(ref, delta)
    return RO.rollout(params, ref, K, x0, cfg=RO.SIMULATION.replace(n_steps=n_steps), u_max=u_max)


def reference_on(ref: R.Reference, t) -> np.ndarray:
    """x_ref at the times t, shape (len(t), 4)."""
    import jax

    return np.asarray(jax.vmap(lambda s: R.reference_state(ref, s))(jnp.asarray(t)))


def xi_reference_on(ref: R.Reference, t) -> np.ndarray:
    import jax

    return np.asarray(jax.vmap(lambda s: R.reference_xi(ref, s))(jnp.asarray(t)))


def reference_torque_on(ref: R.Reference, t) -> np.ndarray:
    import jax

    return np.asarray(jax.vmap(lambda s: R.reference_torque(ref, s))(jnp.asarray(t)))


def flags_dict(flags) -> dict:
    d = {k: bool(v) for k, v in flags._asdict().items()}
    d["failed"] = bool(flags.failed)
    return d


def failed_at(tr) -> float | None:
    """Time of the first frozen step (the state stops changing after a flag), or None."""
    if not bool(tr.flags.failed):
        return None
    x = np.asarray(tr.x)
    same = np.all(x[1:] == x[:-1], axis=1)
    k = int(np.argmax(same)) if same.any() else len(x) - 1
    return float(np.asarray(tr.t)[k])


def errors(tr, x_ref) -> tuple[float, float]:
    """(‖x(0) − x_ref(0)‖∞, ‖x(T) − x_ref(T)‖∞)."""
    x = np.asarray(tr.x)
    return float(np.max(np.abs(x[0] - x_ref[0]))), float(np.max(np.abs(x[-1] - x_ref[-1])))


def tracks(tr, x_ref) -> bool:
    """The success criterion (``jaxacro.rollout.tracks``)."""
    e0, eT = errors(tr, x_ref)
    return bool(RO.tracks(tr.flags.failed, eT, e0))


def run_record(tr, x_ref, u_max) -> dict:
    """The per-run part of simulate_NAME.json."""
    e0, eT = errors(tr, x_ref)
    return {
        "umax": u_max,
        "x": np.asarray(tr.x),
        "tau": np.asarray(tr.tau),
        "final_error": eT,
        "initial_error": e0,
        "error_ratio": eT / e0 if e0 > 0 else None,
        "peak_tau": float(np.max(np.abs(np.asarray(tr.tau)))),
        "flags": flags_dict(tr.flags),
        "failed_at": failed_at(tr),
        "tracks": tracks(tr, x_ref),
    }


def lowest_level(grid: list[dict], ok_key: str, evaluate, n_bisect: int = 12):
    """Smallest L with grid[i][ok_key] for every level ≥ L, refined by bisection; None if none.

    grid: evaluations sorted by increasing u_max, the last one the unsaturated run (umax None).
    """
    if not grid[-1][ok_key]:
        return None
    i = len(grid) - 1
    while i > 0 and grid[i - 1][ok_key]:
        i -= 1
    if i == 0:
        return {"level": grid[0]["umax"], "bracket": [None, grid[0]["umax"]]}
    lo = grid[i - 1]["umax"]
    hi = grid[i]["umax"] if grid[i]["umax"] is not None else lo
    for _ in range(n_bisect):
        mid = 0.5 * (lo + hi)
        if evaluate(mid)[ok_key]:
            hi = mid
        else:
            lo = mid
    return {"level": hi, "bracket": [lo, hi]}

"""The study behind ``experiments.certify_walking`` (issue 23; SPEC §14; docs/cycle.md §9): the
three kinds of evidence about a region of post-impact errors, for every gait design and the gain
designed for the cycle, at ±u_max on the default walker and gait.

Per design (K on the gait's μ(t), the registry's; ``cycle-h2-box``: ``cycle.build_cycle`` from
h2-box):

- the first-order regions the project reports: the step-map certificate
  (``walking.certify.certify_step_map``) and the cycle LMIs of the gain (``cycle.build_cycle``),
  both as regions R = {eᵀPe ≤ 1} of post-impact state errors e = x⁺ − x* (``cycle.state_metric``);
- ``proof``: :func:`proof_block`, the validated proof on the real step map
  (``walking.proof``, docs/validated.md §6) of its own region R (the first-order step map's
  Lyapunov shape scaled to a δ-radius), status ``proved`` or ``failed``;
- ``probabilistic``: ``evidence.probabilistic_certificate`` of that R; a screening run with
  fewer starts finds the scale first (:func:`screened_certificate`), then the full sample is
  drawn at it (the certificate is about the final round's i.i.d. sample only);
- ``falsification``: ``evidence.falsify`` against every claim (each first-order region at scale 1,
  the probabilistic region at its scale, the proved one when there is one), aggregated;
- ``empirical_all_walk_radius``: the largest r such that ``emp_n`` starts δ uniform in
  |δ|∞ ≤ r (the same unit draws for every r, the four corners among them) all walk, by bisection;
- the δ-plane figure: the walk outcome on a δ grid, the sections e = Jx δ of the regions, the
  falsification starts (projected on δ).

A start *walks* as in ``evidence.walk_success`` (the walk study's definition).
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

from experiments.common import cli  # noqa: E402
from experiments.common import walk as W  # noqa: E402
from jaxacro import designs as D  # noqa: E402
from jaxacro.errors import InputError, Status  # noqa: E402
from jaxacro.walking import certify as CF  # noqa: E402
from jaxacro.walking import cycle as CY  # noqa: E402
from jaxacro.walking import evidence as EV  # noqa: E402
from jaxacro.walking import impact  # noqa: E402
from jaxacro.walking import proof as PR  # noqa: E402

U_MAX = 10.0  # Nm
CYCLE_DESIGNS = CY.DESIGNS  # the gains designed for the cycle → (start, P-steps)
# the main job's designs: the cycle-designed gain and its start (all of names() at full size
# take ~2 CPU-hours, ~17 CPU-minutes each; ``experiments.certify_walking`` runs them all)
MAIN_DESIGNS = ("h2-box", "cycle-h2-box")
QUICK_DESIGNS = MAIN_DESIGNS
FULL = {
    "n": 10000,
    "n_boundary": 2000,
    "n_steps": 50,
    "beta": 1e-6,
    "screen_n": 1000,
    "screen_boundary": 200,
    "screen_rounds": 8,
    "fal_starts": 256,
    "fal_iterations": 20,
    "fal_k": 3,
    "fal_validate": 64,
    "emp_n": 1000,
    "emp_bisections": 8,
    "grid": 41,
    "cycle_evaluations": None,  # CYCLE_DESIGNS's
    "proof_radii": (3e-6, 1e-6),  # δ-radii tried by the proof (docs/validated.md §6.3)
    "chunk": 256,
}
QUICK = {
    "n": 48,
    "n_boundary": 16,
    "n_steps": 25,
    "beta": 1e-6,
    "screen_n": 48,
    "screen_boundary": 16,
    "screen_rounds": 4,
    "fal_starts": 4,
    "fal_iterations": 2,
    "fal_k": 1,
    "fal_validate": 8,
    "emp_n": 64,
    "emp_bisections": 3,
    "grid": 8,
    "cycle_evaluations": 2,
    "proof_radii": (1e-6,),
    "chunk": 64,
}
WALKER_KEYS = ("m", "l", "b", "I_c", "m_H")  # the contract's walker record (gait.json's, less g)
EMP_HI = 0.2  # the first bracket of the empirical radius (the walk study's ±20%)
EMP_MAX = 0.8  # the bracket is doubled at most up to it
COORDINATES = (
    "e = x+ - x*, the post-impact state error, x = (q1, q2, dq1, dq2), x* = the gait's "
    "post-impact state x_ref(0); delta: e = (0, 0, dq1* delta1, dq2* delta2)"
)


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def names() -> tuple[str, ...]:
    """Every design this study knows: the registry's and the cycle-designed gains."""
    return (*D.names(), *CYCLE_DESIGNS)


def check_design(name: str) -> str:
    """NAME if known, else InputError naming the known designs."""
    if name not in names():
        raise InputError(f"--design {name!r}: not one of {', '.join(names())}")
    return name


def gains(g, wanted, u_max: float, evaluations: int | None, log=_progress) -> dict:
    """name → K (4,) of the designs in ``wanted`` that have a gain on the gait (a registry
    design without one is left out, as in the walking studies); a cycle design is
    ``build_cycle(g, u_max, K_start, evaluations)`` from its start in CYCLE_DESIGNS (its
    certified gain, else left out; evaluations None: the P-steps CYCLE_DESIGNS gives it)."""
    reg = [n for n in wanted if n in D.names()]
    starts = {CYCLE_DESIGNS[n][0] for n in wanted if n in CYCLE_DESIGNS}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # cvxpy's "may be inaccurate"
        built = W.gait_designs(g, sorted(set(reg) | starts))
    out = {n: built[n] for n in reg if n in built}
    for n in wanted:
        start, n_eval = CYCLE_DESIGNS.get(n, (None, None))
        if start in built:
            n_eval = n_eval if evaluations is None else evaluations
            c = CY.build_cycle(g, u_max, built[start], name=n, evaluations=n_eval)
            log(f"[certify_walking] {n}: {c.status}, δ-radius {c.radius_delta:.4g}")
            if c.certified:
                out[n] = np.asarray(c.K, dtype=float)
    return out


def first_order(g, K, u_max: float) -> dict:
    """The first-order regions of gain K (post-impact state errors): kind → {status, P (or
    None), radius_delta, lambda}: ``step_map`` (certify_step_map, λ stated 0.9) and
    ``cycle_lmi`` (the cycle LMIs of K itself, build_cycle with no search)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        sm = CF.certify_step_map(g, K, CF.walking_model(g, u_max))
        cy = CY.build_cycle(g, u_max, K, evaluations=0)
    out = {
        "step_map": {
            "status": str(sm.status),
            "P": CY.state_metric(g, sm.P) if sm.certified else None,
            "lambda": float(sm.lam),
        },
        "cycle_lmi": {
            "status": str(cy.status),
            "P": cy.P_state if cy.certified else None,
            "lambda": float(cy.lambda_achieved) if cy.certified else float(cy.lam),
        },
    }
    for v in out.values():
        v["radius_delta"] = 0.0 if v["P"] is None else EV.radius_delta(g, v["P"])
    return out


def fallback_metric(g, r: float) -> np.ndarray:
    """A region for a design with no first-order one: the relative-error ellipsoid
    Σ (e_i / (x*_i r √2))² ≤ 1 (4 states), whose δ-box radius is r."""
    x0 = np.asarray(g.x0, dtype=float)
    return np.diag(1.0 / (2.0 * r**2 * x0**2))


def proof_block(g, K, u_max: float, radii) -> dict:
    """The contract's ``proof`` record of gain K at ±u_max (issue 23 item 1; docs/validated.md §6).

    ``walking.proof.prove_radius``: the validated proof on the real step map, on the region
    R = {eᵀPe ≤ 1} of the first-order step map's Lyapunov shape scaled to δ-radius r
    (``walking.proof.region_of_radius``), r tried in the order of ``radii`` (the size's
    ``proof_radii``) until one is ``proved``; the record is that proof's (else the last
    attempt's, ``failed``). λ is the proof's validated bound. One attempt takes 35–90 s on an
    idle core (docs/cycle.md §9).
    """
    pf = None
    for r in radii:
        pf = PR.prove_radius(g, K, u_max, r)
        if pf.status == Status.PROVED:
            break
    return pf.as_json()


def _walker(size: dict):
    def walk(g, K, x0s, u_max, n_steps):
        return EV.walk_success(g, K, x0s, u_max, n_steps, chunk=size["chunk"])

    return walk


def delta_starts(g, deltas) -> np.ndarray:
    """x⁺_0 = (q*, dq*·(1 + δ)) for δ (n, 2)."""
    x0 = np.asarray(g.x0, dtype=float)
    d = np.asarray(deltas, dtype=float).reshape(-1, 2)
    return np.concatenate([np.broadcast_to(x0[:2], d.shape), x0[2:] * (1.0 + d)], axis=1)


def empirical_radius(g, K, u_max: float, size: dict, seed: int) -> tuple[float, list]:
    """The largest r (bisection, ``emp_bisections`` halvings of the bracket) such that all
    ``emp_n`` starts δ = r·u (u uniform in [−1, 1]², the 4 corners among them; the same u for
    every r) walk ``n_steps``; (r, [(r, all walk)] tried). 0 when even the smallest r tried
    fails."""
    walk = _walker(size)
    rng = np.random.default_rng((seed, 7))
    u = rng.uniform(-1.0, 1.0, size=(size["emp_n"], 2))
    u[:4] = [[1, 1], [1, -1], [-1, 1], [-1, -1]]
    tried = []

    def ok(r):
        res = bool(np.all(walk(g, K, delta_starts(g, r * u), u_max, size["n_steps"])))
        tried.append((float(r), res))
        return res

    lo, hi = 0.0, EMP_HI
    while ok(hi):
        lo, hi = hi, 2 * hi
        if hi > EMP_MAX:
            return lo, tried
    for _ in range(size["emp_bisections"]):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo, tried


def screened_certificate(g, K, P, u_max: float, size: dict, seed: int):
    """(certificate, screen): a screening ``probabilistic_certificate`` (screen_n + screen_boundary
    starts, shrinking) finds the scale s0; the full one is drawn in s0R (P/s0²) and its scale is
    reported relative to P (s = s0 · s1)."""
    walk = _walker(size)
    screen = EV.probabilistic_certificate(
        g, K, P, u_max, n=size["screen_n"], n_boundary=size["screen_boundary"],
        n_steps=size["n_steps"], beta=size["beta"], seed=seed + 100,
        max_rounds=size["screen_rounds"], walk=walk,
    )  # fmt: skip
    s0 = screen.scale
    cert = EV.probabilistic_certificate(
        g, K, np.asarray(P) / s0**2, u_max, n=size["n"], n_boundary=size["n_boundary"],
        n_steps=size["n_steps"], beta=size["beta"], seed=seed, walk=walk,
    )  # fmt: skip
    cert = cert._replace(P=np.asarray(P, dtype=float), scale=s0 * cert.scale)
    return cert, screen


def falsification(g, K, claims: dict, u_max: float, size: dict, seed: int) -> tuple[dict, dict]:
    """``evidence.falsify`` against every claim (name → (P, scale, λ)); (the contract's
    aggregated record, name → the claim's own record). found_failure: any claim falsified;
    worst_start / worst_margin: of the first falsified claim (in the order given), else of the
    claim with the largest margin."""
    walk = _walker(size)
    per = {}
    for i, (name, (P, scale, lam)) in enumerate(claims.items()):
        f = EV.falsify(
            g, K, P, u_max, n_starts=size["fal_starts"], iterations=size["fal_iterations"],
            k_steps=size["fal_k"], seed=seed + i, scale=scale, lam=lam,
            n_validate=size["fal_validate"], n_steps=size["n_steps"], against=(name,), walk=walk,
        )  # fmt: skip
        per[name] = f
    hit = [f for f in per.values() if f.found_failure]
    pick = hit[0] if hit else max(per.values(), key=lambda f: f.worst_margin)
    rec = {
        "n_starts": size["fal_starts"],
        "iterations": size["fal_iterations"],
        "against": list(per),
        "found_failure": bool(hit),
        "worst_start": [float(v) for v in pick.worst_start],
        "worst_margin": float(pick.worst_margin),
    }
    detail = {
        n: f.to_json()
        | {
            "scale": f.scale,
            "k_steps": f.k_steps,
            "best_gradient": f.best_gradient,
            "best_random": f.best_random,
            "n_validated": f.n_validated,
            "failures": f.failures,
        }
        for n, f in per.items()
    }
    return rec, detail


def outcome_grid(g, K, u_max: float, span: float, size: dict) -> dict:
    """Walk outcome on a grid × grid of δ in [−span, span]²."""
    d = np.linspace(-span, span, size["grid"])
    D1, D2 = np.meshgrid(d, d, indexing="xy")
    deltas = np.stack([D1.ravel(), D2.ravel()], axis=1)
    ok = _walker(size)(g, K, delta_starts(g, deltas), u_max, size["n_steps"])
    return {"delta": d, "walks": ok.reshape(D1.shape)}


def _delta_section(g, P) -> np.ndarray:
    Jx = EV.delta_map(g)
    return Jx.T @ np.asarray(P) @ Jx


def figure(g, name: str, rec: dict, detail: dict, grid: dict, path) -> None:
    """The δ-plane figure of one design (module docstring)."""
    fig, ax = plt.subplots(figsize=(6.2, 5.6))
    d = grid["delta"]
    ax.pcolormesh(
        d, d, grid["walks"].astype(float), cmap="RdYlGn", vmin=0, vmax=1, shading="nearest",
        alpha=0.45,
    )  # fmt: skip
    th = np.linspace(0, 2 * np.pi, 400)
    circle = np.stack([np.cos(th), np.sin(th)])

    def ellipse(P, s, **kw):
        S = _delta_section(g, P) / s**2
        L = np.linalg.cholesky(S)
        pts = np.linalg.solve(L.T, circle)
        ax.plot(pts[0], pts[1], **kw)

    styles = {"step_map": ("tab:blue", "--"), "cycle_lmi": ("tab:purple", "-.")}
    for kind, fo in detail["first_order"].items():
        if fo["P"] is not None:
            c, ls = styles.get(kind, ("k", ":"))
            ellipse(fo["P"], 1.0, color=c, ls=ls, lw=1.4, label=f"first order: {kind}")
    pr = rec["probabilistic"]
    if pr["P"] is not None:
        ellipse(pr["P"], pr["scale"], color="tab:green", lw=2.0,
                label=f"probabilistic (ε = {pr['epsilon']:.2g})")  # fmt: skip
    proof = rec["proof"]
    if proof["status"] == "proved":
        r = proof["radius_delta"]
        ax.add_patch(plt.Rectangle((-r, -r), 2 * r, 2 * r, fill=False, color="k", lw=2))
        ax.plot([], [], color="k", lw=2, label="proved δ-box")
    else:
        ax.plot([], [], " ", label=f"proof: {proof['status']} (no proved region)")
    r = rec["empirical_all_walk_radius"]
    ax.add_patch(plt.Rectangle((-r, -r), 2 * r, 2 * r, fill=False, color="tab:orange", lw=1.2))
    ax.plot([], [], color="tab:orange", lw=1.2, label=f"empirical all-walk box r = {r:.3g}")
    x0 = np.asarray(g.x0, dtype=float)
    for kind, f in detail["falsification"].items():
        dl = np.clip((np.asarray(f["worst_start"])[2:] - x0[2:]) / x0[2:], d[0], d[-1])
        mk = "x" if f["found_failure"] else "o"
        what = "failure" if f["found_failure"] else "worst"
        lab = f"falsification vs {kind}: {what} (δ part, clipped to the frame)"
        ax.plot(dl[0], dl[1], mk, color="k", ms=7, mfc="none", label=lab)
    ax.set_xlim(d[0], d[-1])
    ax.set_ylim(d[0], d[-1])
    ax.set_xlabel("δ1 (relative dq1 error)")
    ax.set_ylabel("δ2 (relative dq2 error)")
    ax.set_title(f"{name}: walks {grid['n_steps']} steps at ±{grid['u_max']:g} Nm (green)",
                 fontsize=10)  # fmt: skip
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    cli.save_figure(fig, path, dpi=110)
    plt.close(fig)


def design_study(g, name: str, K, u_max: float, size: dict, seed: int, log):
    """(contract record, detail record, outcome grid) of one design."""
    t = {}
    t0 = time.perf_counter()
    fo = first_order(g, K, u_max)
    t["first_order"] = time.perf_counter() - t0
    kind = next((k for k in ("cycle_lmi", "step_map") if fo[k]["P"] is not None), None)
    t0 = time.perf_counter()
    r_emp, tried = empirical_radius(g, K, u_max, size, seed)
    t["empirical"] = time.perf_counter() - t0
    if kind is None:
        P, lam, region = fallback_metric(g, max(r_emp, 1e-3)), CF.STEP_LAMBDA, "fallback"
    else:
        P, lam, region = fo[kind]["P"], fo[kind]["lambda"], kind
    log(f"[certify_walking] {name}: region {region}, empirical radius {r_emp:.4g}")
    t0 = time.perf_counter()
    proof = proof_block(g, K, u_max, size["proof_radii"])
    t["proof"] = time.perf_counter() - t0
    log(f"[certify_walking] {name}: proof {proof['status']} in {proof['seconds']:.0f} s")
    t0 = time.perf_counter()
    cert, screen = screened_certificate(g, K, P, u_max, size, seed)
    t["probabilistic"] = time.perf_counter() - t0
    log(
        f"[certify_walking] {name}: probabilistic scale {cert.scale:.4g}, δ-radius "
        f"{cert.radius_delta:.4g}, {cert.failures} failures, ε {cert.epsilon:.3g}"
    )
    claims = {f"first_order:{k}": (v["P"], 1.0, lam) for k, v in fo.items() if v["P"] is not None}
    claims["probabilistic"] = (P, cert.scale, lam)
    if proof["status"] == "proved":
        claims["proof"] = (np.asarray(proof["P"]), 1.0, proof["lambda"])
    t0 = time.perf_counter()
    fal, fal_detail = falsification(g, K, claims, u_max, size, seed)
    t["falsification"] = time.perf_counter() - t0
    for claim, f in fal_detail.items():
        log(
            f"[certify_walking] {name}: falsification vs {claim}: "
            f"{f['failures']} of {f['n_validated']} best starts fail"
        )
    rad = [fo[k]["radius_delta"] for k in fo] + [cert.radius_delta, r_emp]
    span = min(0.6, 1.25 * max(max(rad), 0.05))
    t0 = time.perf_counter()
    grid = outcome_grid(g, K, u_max, span, size) | {"n_steps": size["n_steps"], "u_max": u_max}
    t["grid"] = time.perf_counter() - t0
    rec = {
        "K": [float(k) for k in K],
        "x_star": [float(v) for v in g.x0],
        "empirical_all_walk_radius": float(r_emp),
        "proof": proof,
        "probabilistic": cert.to_json(),
        "falsification": fal,
    }
    detail = {
        "region": region,
        "first_order": fo,
        "probabilistic_rounds": [list(r) for r in cert.rounds],
        "probabilistic_boundary_failures": cert.boundary_failures,
        "screen_rounds": [list(r) for r in screen.rounds],
        "falsification": fal_detail,
        "empirical_tried": tried,
        "seconds": t,
    }
    return rec, detail, grid


def study(wanted=None, u_max: float = U_MAX, quick: bool = False, seed: int = 0, log=_progress):
    """(walking_cert.json record, detail record, name → grid)."""
    size = QUICK if quick else FULL
    g = W.default_gait(W.FULL["gait_n"])
    wanted = tuple(QUICK_DESIGNS if quick else names()) if wanted is None else tuple(wanted)
    Ks = gains(g, wanted, u_max, size["cycle_evaluations"], log)
    if not Ks:
        raise InputError(f"none of {', '.join(wanted)} has a gain on the gait")
    designs, details, grids = {}, {}, {}
    for name, K in Ks.items():
        t0, c0 = time.perf_counter(), time.process_time()
        designs[name], details[name], grids[name] = design_study(g, name, K, u_max, size, seed, log)
        details[name]["wall_s"] = time.perf_counter() - t0
        details[name]["cpu_s"] = time.process_time() - c0
        log(f"[certify_walking] {name} done in {details[name]['wall_s']:.1f} s")
    rec = {
        "u_max": float(u_max),
        "n_steps": size["n_steps"],
        "step_min": float(impact.default_step_min(g.walker, g.a)),
        "gait": {
            "a": float(g.a),
            "T": float(g.T),
            "x0": [float(v) for v in g.x0],
            "w_coeffs": [float(v) for v in g.w_coeffs],
            "walker": {k: g.walker.to_dict()[k] for k in WALKER_KEYS},
        },
        "coordinates": COORDINATES,
        "designs": designs,
    }
    detail = {"quick": bool(quick), "seed": seed, "sizes": size, "designs": details}
    return rec, detail, grids


def _yes(b) -> str:
    return "yes" if b else "no"


def _proof_cell(pf: dict) -> str:
    """The proof column: status, and the δ-radius and λ of a proved region."""
    if pf["status"] != "proved":
        return pf["status"]
    return f"proved: δ-radius {pf['radius_delta']:.3g}, λ {pf['lambda']:.3g}"


def markdown(rec: dict, detail: dict) -> str:
    """The results-README section: one row per design."""
    d0 = detail["sizes"]
    lines = [
        "# Walking certificates: proof, probabilistic, falsification (issue 23, docs/cycle.md §9)",
        "",
        f"±{rec['u_max']:g} Nm, {rec['n_steps']} steps, step_min {rec['step_min']:.4g} m. "
        f"Probabilistic: {d0['n']} interior + {d0['n_boundary']} boundary starts, β = "
        f"{d0['beta']:g}; falsification: {d0['fal_starts']} starts × {d0['fal_iterations']} "
        f"Adam iterations (k = {d0['fal_k']}) + random restarts; empirical radius: "
        f"{d0['emp_n']} starts. Radii are δ-box radii (relative velocity errors). Figures: "
        "`walking_cert_<design>.png`.",
        "",
        "| design | first-order radius (step map / cycle LMI) | probabilistic scale | its radius "
        "| ε | empirical all-walk radius | proof | falsified (claims) |",
        "|---|---|---:|---:|---:|---:|---|---|",
    ]
    for name, r in rec["designs"].items():
        det = detail["designs"][name]
        fo = det["first_order"]
        pr = r["probabilistic"]
        hit = [k for k, f in det["falsification"].items() if f["found_failure"]]
        lines.append(
            f"| {name} | {fo['step_map']['radius_delta']:.3g} / "
            f"{fo['cycle_lmi']['radius_delta']:.3g} | {pr['scale']:.3g} | "
            f"{pr['radius_delta']:.3g} | {pr['epsilon']:.2g} | "
            f"{r['empirical_all_walk_radius']:.3g} | {_proof_cell(r['proof'])} | "
            f"{_yes(hit)}{' (' + ', '.join(hit) + ')' if hit else ''} |"
        )
    lines += [
        "",
        "proof: `walking.proof` (docs/validated.md §6) on its own region R, the first-order "
        "step map's Lyapunov shape scaled to the δ-radius shown (the largest of the tried radii "
        "that closed), λ its validated contraction bound.",
        "",
    ]
    return "\n".join(lines)


def write(out, wanted=None, u_max: float = U_MAX, quick: bool = False, seed: int = 0):
    """Runs the study and writes DIR/walking_cert.json, walking_cert_detail.json,
    walking_cert.md and one figure per design."""
    out = Path(out)
    rec, detail, grids = study(wanted, u_max, quick, seed)
    cli.write_json(out / "walking_cert.json", rec)
    cli.write_json(out / "walking_cert_detail.json", detail)
    g = W.default_gait(W.FULL["gait_n"])  # solved once per process: the study's gait
    for name in rec["designs"]:
        figure(g, name, rec["designs"][name], detail["designs"][name], grids[name],
               out / f"walking_cert_{name}.png")  # fmt: skip
    cli.write_text(out / "walking_cert.md", markdown(rec, detail))
    _progress(f"wrote {out / 'walking_cert.json'} and {len(rec['designs'])} figures")
    return rec

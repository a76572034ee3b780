"""Mutation check: plant known bugs one at a time and see whether the fast tests catch them.

Each mutant is one text substitution in one library file, applied in a temporary copy of the
tree (never in the working tree); the listed fast tests run on that copy (``pytest -x -m "not
slow"``, with a timeout) and the mutant is *killed* if they fail, *survived* if they pass. The
unmutated copy is run first (baseline): if it fails, nothing is reported.

    python tools/mutate.py                 # every mutant (about 45 minutes on 2 busy cores)
    python tools/mutate.py --check         # only check that every pattern matches exactly once
    python tools/mutate.py --only mu1-1pct proj-55pct
    python tools/mutate.py --list

A pattern that matches zero or several times is reported loudly (PATTERN NOT FOUND /
AMBIGUOUS) and counts as a failure of the check: after a refactor, update the row of MUTANTS.
Exit status 0 iff every mutant was found exactly once and killed.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).resolve().parents[1]


class Mutant(NamedTuple):
    name: str
    file: str  # relative to the repository root
    old: str  # must occur exactly once in the file
    new: str
    tests: tuple  # pytest arguments (files or node ids), fastest first


# Where each mutated module lives: one table, so that a move (the walking subpackage) is one
# edit here. `--check` reports any row whose file or pattern no longer matches exactly once.
FILES = {
    "activeset": "jaxacro/activeset.py",
    "coords": "jaxacro/coords.py",
    "designs": "jaxacro/designs.py",
    "errordyn": "jaxacro/errordyn.py",
    "gait": "jaxacro/walking/gait.py",
    "impact": "jaxacro/walking/impact.py",
    "integrators": "jaxacro/integrators.py",
    "lmi": "jaxacro/lmi.py",
    "model": "jaxacro/model.py",
    "montecarlo": "jaxacro/montecarlo.py",
    "poincare": "jaxacro/walking/poincare.py",
    "polytopes": "jaxacro/polytopes.py",
    "projection": "jaxacro/projection.py",
    "reference": "jaxacro/reference.py",
    "refine": "jaxacro/refine.py",
    "rollout": "jaxacro/rollout.py",
    "satcert": "jaxacro/satcert.py",  # the one-step certificates
    "satcert-walking": "jaxacro/walking/certify.py",  # satcert's former walking half
    "walking": "jaxacro/walking/hybrid.py",
}

# test groups (fastest first; pytest stops at the first failure)
PHYS = ("tests/lib/test_physics.py",)
MODEL = PHYS + ("tests/lib/test_model.py",)
COORDS = PHYS + ("tests/lib/test_coords.py",)
CERT = ("tests/lib/test_certificate.py",)
LMI = ("tests/lib/test_lmi.py",)
DESIGNS = ("tests/lib/test_designs.py",)
POLY = ("tests/lib/test_polytopes.py",)
LIN = ("tests/lib/test_linearisation.py", "tests/lib/test_reference.py")
REF = ("tests/lib/test_reference.py",)
FLAGS = ("tests/lib/test_flags.py",)
ROLL = ("tests/lib/test_rollout.py",)
REFINE = ("tests/lib/test_refine.py",)
INTEG = ("tests/lib/test_integrators.py",)
WALK = ("tests/lib/test_walking.py",)
IMPACT = ("tests/lib/test_impact.py",)
GAIT = ("tests/lib/test_gait.py",)
WCERT = ("tests/lib/test_walk_cert.py",)
SATCERT = ("tests/lib/test_satcert.py",)
ACTIVE = ("tests/lib/test_activeset.py",)
MC = ("tests/lib/test_montecarlo.py",)
WCASES = ("tests/lib/test_walking_cases.py",)  # hand-built walks: plant ≠ model, bad impacts, peak
FALL = (
    "tests/lib/test_walking_cases.py::test_a_fall_is_flagged_where_the_stance_leg_passes_the_horizontal",
)
SAT_EDGE = ("tests/lib/test_satcert.py::test_check_refuses_an_ellipsoid_just_outside_its_regions",)
STEP_EDGE = (
    "tests/lib/test_walk_cert.py::"
    "test_step_map_check_refuses_an_ellipsoid_just_outside_the_torque_region",
)
SCHED_EDGE = (
    "tests/lib/test_walk_cert.py::"
    "test_scheduled_certificate_is_refused_when_its_recheck_finds_the_torque_region_exceeded",
)
MC_SAT = ("tests/lib/test_montecarlo.py::test_saturated_fraction_counts_the_nodes_at_the_limit",)
ACTIVE_SHORTCUT = (
    "tests/lib/test_activeset.py::"
    "test_projector_solves_when_the_given_q_does_not_certify_the_target",
)
MC_PLANTS = ("tests/lib/test_montecarlo.py::test_mismatched_sweep_equals_each_plants_rollout",)
DESIGNS_SAMPLES = ("tests/lib/test_designs.py::test_the_built_certificate_checks_every_sample",)

# One table: (name, file, old, new, tests). Keep patterns short (one expression); the rows are
# easy to edit after a refactor: `--check` says which patterns no longer match exactly once.
# fmt: off
MUTANTS = [
    # --- the certificate (lmi.certify)
    Mutant("cert-accepts-margin>-1", FILES["lmi"],
           'margin > rtol * max(', 'margin > -1 + 0 * rtol * max(', CERT),
    Mutant("cert-best-not-worst", FILES["lmi"], 'margin = min(res)', 'margin = max(res)', CERT),
    Mutant("cert-ignores-samples", FILES["lmi"],
           'A_sets.append(vertex_matrices(samples))',
           'A_sets.append(vertex_matrices(vertices))', CERT),
    # --- the LMI designs and the projector (lmi.vertex_lmis is shared by all of them)
    Mutant("h2-input-weight-x2", FILES["lmi"],
           '+ wu * r**2 * z[0, 0]', '+ 2 * wu * r**2 * z[0, 0]', LMI),
    Mutant("vertex-lmi-rhs-sign", FILES["lmi"], 'M = M + R', 'M = M - R', LMI),
    Mutant("quadstab-margin-55pct", FILES["lmi"],
           'rhs=margin * np.eye(4)', 'rhs=0.55 * margin * np.eye(4)', DESIGNS),
    Mutant("proj-55pct", FILES["lmi"],
           'M = M + decay * Qt', 'M = M + 0.55 * decay * Qt', REFINE),
    Mutant("proj-shortcut-accepts-infeasible", FILES["projection"],
           'skip and self.lmi_slack(K_t, Q) > 0', 'skip and self.lmi_slack(K_t, Q) > -1e3', REFINE),
    # --- the refinement's loss (refine.py)
    Mutant("loss-no-tracking", FILES["refine"],
           '+ cfg.w_track * track', '+ 0.0 * track', REFINE),
    Mutant("loss-no-barrier", FILES["refine"],
           '+ cfg.w_sing * barrier', '+ 0.0 * barrier', REFINE),
    Mutant("loss-peak-unmasked", FILES["refine"],
           'smooth_max(a, cfg.temp, where=alive)', 'smooth_max(a, cfg.temp)', REFINE),
    # --- the model: one θ coefficient off by 1% (shared by all the code), the dynamics, C, G
    Mutant("theta1-1pct", FILES["model"],
           'theta1=(p.m1 + p.m2)', 'theta1=1.01 * (p.m1 + p.m2)', MODEL),
    Mutant("theta2-1pct", FILES["model"],
           'theta2=p.m2 * p.l2**2', 'theta2=1.01 * p.m2 * p.l2**2', MODEL),
    Mutant("theta3-1pct", FILES["model"],
           'theta3=p.m2 * p.l1', 'theta3=1.01 * p.m2 * p.l1', MODEL),
    Mutant("theta4-1pct", FILES["model"],
           'theta4=(p.m1 + p.m2)', 'theta4=1.01 * (p.m1 + p.m2)', MODEL),
    Mutant("theta5-1pct", FILES["model"],
           'theta5=p.m2 * p.l2', 'theta5=1.01 * p.m2 * p.l2', MODEL),
    Mutant("dynamics-centrifugal-1pct", FILES["model"],
           '+ dq2**2) + th.g', '+ 1.01 * dq2**2) + th.g', MODEL),
    Mutant("coriolis-C21-sign", FILES["model"],
           '[s2 * dq[0], 0 * s2]', '[-s2 * dq[0], 0 * s2]', MODEL),
    Mutant("gravity-G2-sign", FILES["model"],
           ', -th.theta5 * th.g * s12]', ', th.theta5 * th.g * s12]', MODEL),
    Mutant("energy-kinetic-1pct", FILES["model"],
           'kinetic = 0.5 * dq', 'kinetic = 0.505 * dq', MODEL),
    # --- the linearising coordinates
    Mutant("p-of-q-c-1pct", FILES["coords"],
           '0.5 * q2 + c * branch', '0.5 * q2 + 1.01 * c * branch', COORDS),
    Mutant("alpha-1pct", FILES["coords"],
           'alpha_ = (d11_ * r2', 'alpha_ = 1.01 * (d11_ * r2', COORDS),
    # --- the error dynamics μ(t)
    Mutant("mu1-1pct", FILES["errordyn"],
           'sigma * dinv * (-r1 / s)', '1.01 * sigma * dinv * (-r1 / s)', LIN),
    Mutant("mu3-sign-flip-q2>pi", FILES["errordyn"],
           'sigma * dinv / s]', 'jnp.where(x[1] > jnp.pi, -1.0, 1.0) * sigma * dinv / s]', LIN),
    Mutant("mu2-1pct", FILES["errordyn"], '1.0 / d11, sigma', '1.01 / d11, sigma', LIN),
    # --- polytopes: hull vertices/facets, containment
    Mutant("hull-drops-a-vertex", FILES["polytopes"],
           'm[np.sort(h.vertices)]', 'm[np.sort(h.vertices)[1:]]', POLY),
    Mutant("contains-loose", FILES["polytopes"],
           '<= rtol * scale, axis=1)', '<= 1e-3 * scale, axis=1)', POLY),
    # --- the reference step
    Mutant("reference-start-angle", FILES["reference"],
           'jnp.stack([-a, jnp.pi + 2 * a])', 'jnp.stack([-a, jnp.pi + 2.02 * a])', REF),
    Mutant("reference-hermite-h11-sign", FILES["integrators"],
           'h11 = t3 - t2', 'h11 = t2 - t3', REF + INTEG),
    # --- the rollout: singular flag, RK4 weights, saturation, reference at the stage times
    Mutant("singular-flag-0.3smin", FILES["rollout"],
           '(abs_s < s_min)', '(abs_s < 0.3 * s_min)', FLAGS),
    Mutant("singular-flag-initial-0.3smin", FILES["rollout"],
           'jnp.abs(ev0.s) < s_min', 'jnp.abs(ev0.s) < 0.3 * s_min', FLAGS),
    Mutant("rollout-rk4-weights", FILES["integrators"],  # rk4_fsal, the rollout's step
           '(a + 2 * b + 2 * c + d),\n', '(a + 2 * b + c + 2 * d),\n', ROLL),
    Mutant("rollout-saturation-clip", FILES["rollout"],
           'jnp.clip(tau_u, -u_max, u_max)', 'jnp.clip(tau_u, -u_max, 1.5 * u_max)', ROLL),
    Mutant("rollout-reference-held-mid-step", FILES["rollout"],
           'at_inner = jax.tree_util.tree_map(lambda v: v[1::2], drives)',
           'at_inner = jax.tree_util.tree_map(lambda v: v[0:-1:2], drives)', ROLL),
    Mutant("rollout-control-xi4-ref", FILES["rollout"],
           'r1 * dq1 + r2 * dq2 - xi_ref[3]', 'r1 * dq1 + r2 * dq2 - 1.001 * xi_ref[3]', ROLL),
    Mutant("rollout-fell-at-pi", FILES["rollout"],
           '(jnp.abs(x_new[0]) >= jnp.pi / 2)', '(jnp.abs(x_new[0]) >= jnp.pi)', ROLL),
    Mutant("rollout-nonfinite-ignored", FILES["rollout"],
           'flags.nonfinite | ~finite', 'flags.nonfinite', FLAGS + ROLL),
    # --- the refinement loop, the reference's shooting, the parameter checks
    Mutant("refine-accepts-rejected", FILES["refine"],
           'accepted = bool(c.certified)', 'accepted = True', REFINE),
    Mutant("reference-shooting-tol-1e-3", FILES["reference"],
           'tol: float = 1e-13', 'tol: float = 1e-3', REF),
    Mutant("lemma-theta1-check-loose", FILES["model"],
           'if not th.theta1 > th.theta3:', 'if not th.theta1 > 0.5 * th.theta3:', MODEL),
    Mutant("lemma-theta2-check-loose", FILES["model"],
           'if not th.theta2 > th.theta3:', 'if not th.theta2 > 0.5 * th.theta3:', MODEL),
    # --- the shared integrators
    Mutant("integrators-rk4-weights", FILES["integrators"],  # rk4_step
           '(a + 2 * b + 2 * c + d), x, k1', '(a + 2 * b + c + 2 * d), x, k1', INTEG),
    Mutant("integrators-hermite-h10", FILES["integrators"],
           'h10 = t3 - 2 * t2 + theta', 'h10 = t3 - t2 + theta', INTEG),
    # --- the multi-step walk (walking.py): the plant's impact and guard, the impact's checks,
    # the peak torque over every node, the fall
    Mutant("walk-impact-controller-model", FILES["walking"],
           'r = impact.impact_full(w, x_minus)', 'r = impact.impact_full(g.walker, x_minus)',
           WCASES + WALK),
    Mutant("walk-guard-controller-model", FILES["walking"],
           'touch = impact.guard_crossed(w, x, f0, x1s, f1, h, step_min)',
           'touch = impact.guard_crossed(g.walker, x, f0, x1s, f1, h, step_min)', WCASES + WALK),
    Mutant("walk-no-lift-off-check", FILES["walking"],
           '(r.impulse[1] <= 0) | (r.lift_off[1] <= 0) | ~good', '(r.impulse[1] <= 0) | ~good',
           WCASES + WALK),
    Mutant("walk-no-impulse-check", FILES["walking"],
           '(r.impulse[1] <= 0) | (r.lift_off[1] <= 0) | ~good', '(r.lift_off[1] <= 0) | ~good',
           WCASES + WALK),
    Mutant("walk-peak-skips-first-node", FILES["walking"],
           'jnp.abs(tau0), jnp.zeros(()))', '0.0 * jnp.abs(tau0), jnp.zeros(()))', WCASES + WALK),
    Mutant("walk-fell-at-pi", FILES["walking"],
           'jnp.abs(x1s[0]) >= jnp.pi / 2', 'jnp.abs(x1s[0]) >= jnp.pi', FALL + WALK),
    # --- the impact map and the guard (impact.py)
    Mutant("impact-inertia-half", FILES["impact"],
           'De + w.I_c * (j.T @ j)', 'De + 0.5 * w.I_c * (j.T @ j)', IMPACT),
    Mutant("impact-relabel-dq2-sign", FILES["impact"],
           'x[2] + x[3], -x[3]]', 'x[2] + x[3], x[3]]', IMPACT),
    Mutant("impact-lift-off-sign", FILES["impact"],
           'lift_off=dqe_plus[2:]', 'lift_off=-dqe_plus[2:]', IMPACT),
    Mutant("guard-ignores-step-min", FILES["impact"],
           'return jnp.maximum(swing_height(w, q, ground), step_min - swing_ahead(w, q))',
           'return swing_height(w, q, ground) + 0 * step_min', IMPACT),
    # --- the periodic gait (gait.py)
    Mutant("gait-periodic-without-impact", FILES["gait"],
           'dq_plus = impact.impact(w, xT)[0][2:]', 'dq_plus = xT[2:]', GAIT),
    Mutant("gait-end-angle", FILES["gait"],
           'jnp.stack([a, jnp.pi - 2 * a])', 'jnp.stack([a, jnp.pi - 2.02 * a])', GAIT),
    Mutant("gait-torque-rectangle-rule", FILES["gait"],
           'jnp.full(n + 1, h).at[0].set(h / 2).at[-1].set(h / 2)', 'jnp.full(n + 1, h)',
           ("tests/lib/test_gait.py::test_torque_objective_is_the_trapezoid_integral_of_tau_squared",)),
    # --- the return map and its Jacobians (poincare.py)
    Mutant("poincare-no-saltation", FILES["poincare"],
           'S = jnp.eye(4) - jnp.outer(dxiT, grad_y_xi) / (grad_y_xi @ dxiT)',
           'S = jnp.eye(4) + 0 * jnp.outer(dxiT, grad_y_xi)', GAIT + WCERT),
    Mutant("poincare-fd-step-5pct", FILES["poincare"],
           '(out[:4] - out[4:]).T / (2 * eps)', '(out[:4] - out[4:]).T / (2.1 * eps)', GAIT),
    Mutant("poincare-error-1pct-ref", FILES["poincare"],
           'e = coords.to_xi(w, x) - coords.to_xi(w, xr)',
           'e = coords.to_xi(w, x) - 1.01 * coords.to_xi(w, xr)', GAIT),
    # --- the saturation certificates' numpy check (satcert.py): inclusion loosened by 10%
    Mutant("satcert-inclusion-10pct", FILES["satcert"],
           'and inc <= 1.0', 'and inc <= 1.1', SAT_EDGE + SATCERT),
    Mutant("satcert-corners-10pct", FILES["satcert"],
           'and cor <= 1.0\n        and np.isfinite', 'and cor <= 1.1\n        and np.isfinite',
           SAT_EDGE + SATCERT),
    Mutant("satcert-walk-torque-10pct", FILES["satcert-walking"],
           'tq <= 1.0 and cor <= 1.0', 'tq <= 1.1 and cor <= 1.0', STEP_EDGE + WCERT),
    Mutant("satcert-scheduled-inclusion-10pct", FILES["satcert-walking"],
           'inc <= 1 and imp <= 1', 'inc <= 1.1 and imp <= 1', SCHED_EDGE + WCERT),
    # --- the hull's inclusion test (polytopes.contains) loosened by 10% of the scale
    Mutant("contains-loose-10pct", FILES["polytopes"],
           '<= rtol * scale, axis=1)', '<= 0.1 * scale, axis=1)', POLY),
    # --- the working-set solvers (activeset.py)
    Mutant("activeset-violation-tol-loose", FILES["activeset"],
           'viol = np.flatnonzero(r > tol)', 'viol = np.flatnonzero(r > tol + 1e-2)', ACTIVE),
    Mutant("activeset-projector-tol-loose", FILES["projection"],
           'viol = np.flatnonzero(r > self.tol)', 'viol = np.flatnonzero(r > self.tol + 1e-2)',
           ACTIVE),
    Mutant("activeset-shortcut-accepts-infeasible", FILES["projection"],
           'not force_sdp and self.lmi_slack(K_t, Q) > 0',
           'not force_sdp and self.lmi_slack(K_t, Q) > -1e3', ACTIVE_SHORTCUT + ACTIVE),
    # --- the Monte-Carlo sweep (montecarlo.py)
    Mutant("mc-peak-skips-first-node", FILES["montecarlo"],
           'peak = jnp.max(abs_tau, axis=-1)', 'peak = jnp.max(abs_tau[..., 1:], axis=-1)',
           MC_PLANTS + MC),
    Mutant("mc-mismatch-ignored", FILES["montecarlo"],
           'mismatch = bool(np.any(sample.plant_rel != 0))', 'mismatch = False', MC_PLANTS + MC),
    Mutant("mc-stats-include-flagged", FILES["montecarlo"],
           'peak_tau=_dist(o.peak_tau[ok])', 'peak_tau=_dist(o.peak_tau)', MC),
    Mutant("mc-sat-fraction-strict", FILES["montecarlo"],
           '(abs_tau >= u_max * (1 - 1e-12))', '(abs_tau > u_max * (1 + 1e-12))', MC_SAT + MC),
    # --- the registry (designs.py)
    Mutant("designs-certificate-ignores-samples", FILES["designs"],
           'lmi.certify(res.K, poly.vertices, mu, Q=res.Q)',
           'lmi.certify(res.K, poly.vertices, poly.vertices, Q=res.Q)', DESIGNS_SAMPLES + DESIGNS),
    Mutant("designs-h2-prism-on-the-box", FILES["designs"],
           '("h2-prism", "prism", "h2"', '("h2-prism", "box", "h2"', DESIGNS),
]
# fmt: on


def _copy_tree(dest: Path) -> None:
    """Copy the files git knows (tracked and untracked-not-ignored) of ROOT to dest."""
    try:
        out = subprocess.run(
            ["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"],
            cwd=ROOT,
            capture_output=True,
            check=True,
        ).stdout.decode()
        files = [f for f in out.split("\0") if f]
    except (OSError, subprocess.CalledProcessError):
        files = [
            str(p.relative_to(ROOT))
            for d in ("jaxacro", "tests", "experiments", "tools")
            for p in (ROOT / d).rglob("*")
            if p.is_file() and "__pycache__" not in p.parts
        ]
        files += ["pyproject.toml"]
    for f in files:
        src = ROOT / f
        if src.is_file():
            (dest / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / f)


def _run_tests(tree: Path, tests, timeout: float, python: str):
    """(status, seconds, first failing test or '') for pytest on ``tests`` in ``tree``."""
    cmd = [python, "-m", "pytest", "-x", "-q", "-m", "not slow", "-p", "no:cacheprovider", *tests]
    env = dict(os.environ, PYTHONPATH=str(tree), PYTHONDONTWRITEBYTECODE="1")
    # JAX's persistent compilation cache is keyed by the compiled program: unchanged functions
    # (the reference step, ...) compile once per run; a mutated one misses the cache
    env.setdefault("JAX_COMPILATION_CACHE_DIR", str(tree / ".jax-cache"))
    env.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
    t0 = time.perf_counter()
    try:
        r = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return "TIMEOUT", time.perf_counter() - t0, ""
    dt = time.perf_counter() - t0
    out = r.stdout + r.stderr
    m = re.search(r"^(FAILED|ERROR) (\S+)", out, re.M)
    first = m.group(2) if m else ""
    if r.returncode == 0:
        return "passed", dt, ""
    if r.returncode == 1:
        return "failed", dt, first
    if r.returncode == 5:
        return "NO TESTS", dt, ""
    return f"error rc={r.returncode}", dt, first or out.strip().splitlines()[-1][:80]


def _match_count(tree: Path, m: Mutant) -> int:
    path = tree / m.file
    return path.read_text().count(m.old) if path.is_file() else 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python tools/mutate.py", description=__doc__.split("\n")[0])
    ap.add_argument("--only", nargs="+", metavar="NAME", help="run only these mutants")
    ap.add_argument("--list", action="store_true", help="list the mutants and exit")
    ap.add_argument("--check", action="store_true", help="only check the patterns")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per mutant (600)")
    ap.add_argument("--no-baseline", action="store_true", help="skip the unmutated run")
    ap.add_argument("--python", default=sys.executable, help="interpreter running pytest")
    args = ap.parse_args(argv)

    mutants = MUTANTS
    if args.only:
        unknown = set(args.only) - {m.name for m in MUTANTS}
        if unknown:
            ap.error(f"unknown mutant(s) {sorted(unknown)}; see --list")
        mutants = [m for m in MUTANTS if m.name in args.only]
    if args.list:
        for m in mutants:
            print(f"{m.name:36s} {m.file:24s} {m.old!r} -> {m.new!r}  [{' '.join(m.tests)}]")
        return 0

    rows, ok = [], True
    with tempfile.TemporaryDirectory(prefix="jaxacro-mutate-") as tmp:
        tree = Path(tmp)
        _copy_tree(tree)
        counts = {m.name: _match_count(tree, m) for m in mutants}
        for m in mutants:
            if counts[m.name] != 1:
                ok = False
                what = (
                    "PATTERN NOT FOUND" if counts[m.name] == 0 else f"AMBIGUOUS ({counts[m.name]})"
                )
                print(f"!!! {m.name}: {what} in {m.file}: {m.old!r}", file=sys.stderr)
        if args.check:
            print("all patterns match exactly once" if ok else "some patterns do not match once")
            return 0 if ok else 1
        if not args.no_baseline:
            tests = sorted({t for m in mutants for t in m.tests})
            print(f"baseline: {len(tests)} test files on the unmutated tree ...", file=sys.stderr)
            status, dt, first = _run_tests(tree, tests, 4 * args.timeout, args.python)
            print(f"baseline: {status} in {dt:.0f} s {first}", file=sys.stderr)
            if status != "passed":
                print("the unmutated tree fails its tests: no mutation result", file=sys.stderr)
                return 2
        for i, m in enumerate(mutants, 1):
            if counts[m.name] != 1:
                n = counts[m.name]
                rows.append(
                    (m.name, "PATTERN NOT FOUND" if n == 0 else f"AMBIGUOUS ({n})", 0.0, "")
                )
                continue
            path = tree / m.file
            original = path.read_text()
            path.write_text(original.replace(m.old, m.new, 1))
            try:
                status, dt, first = _run_tests(tree, m.tests, args.timeout, args.python)
            finally:
                path.write_text(original)
            result = {"failed": "killed", "passed": "SURVIVED", "TIMEOUT": "killed (timeout)"}.get(
                status, status
            )
            if status.startswith("error"):
                result = f"killed ({status})"
            if result in ("SURVIVED", "NO TESTS"):
                ok = False
            rows.append((m.name, result, dt, first))
            print(f"[{i}/{len(mutants)}] {m.name}: {result} ({dt:.0f} s) {first}", file=sys.stderr)

    w = max(len(r[0]) for r in rows)
    print(f"\n{'mutant':{w}s}  {'result':18s}  {'s':>5s}  first failing test")
    for name, result, dt, first in rows:
        print(f"{name:{w}s}  {result:18s}  {dt:5.0f}  {first}")
    survivors = [r[0] for r in rows if r[1] == "SURVIVED"]
    print(
        f"\n{len(rows)} mutants, {sum(r[1].startswith('killed') for r in rows)} killed, "
        f"survivors: {', '.join(survivors) if survivors else 'none'}"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

"""Monte-Carlo robustness sweeps of the designs: success rate, peak torque, final error.

    python -m experiments.montecarlo [--designs NAME ...] [--n N] [--u-max U ...]
        [--mismatch PCT] [--dq-span F] [--q-span RAD] [--seed S] [--rho R] [--tol TOL]
        [--n-steps N] [--chunk C] [--params FILE] --out DIR

(--umax and --steps are accepted as older spellings of --u-max and --n-steps.) docs/method.md §9.

For each design and saturation level ("none" = unsaturated), N trajectories from the same draws
(``jaxacro.montecarlo.draw``): relative velocity errors δ uniform in ±dq-span (default ±20%, the
paper's test case), position errors uniform in ±q-span rad (default 0), and with --mismatch PCT
a plant whose m1, m2, l1, l2, I1, I2 are each off by a uniform factor in ±PCT% while the
controller keeps the nominal model. Success: no flag and ‖x(T) − x_ref(T)‖∞ ≤
ρ‖x(0) − x_ref(0)‖∞ + tol (ρ = 1, tol = 1e-6; the criterion of ``experiments.simulate``).
Saturated runs locate the saturation switches (``--no-locate`` to skip: ~3× faster).

Writes DIR/montecarlo.json (configuration, criterion, gains, statistics per design and level),
DIR/montecarlo.md (the table), DIR/montecarlo.npz (per-trajectory outcomes), and the plots
DIR/montecarlo_cdf.png (CDFs of peak torque, final error and time saturated per design) and
DIR/montecarlo_success_map.png (success over the (δ1, δ2) plane).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jaxacro  # noqa: F401  (float64)
from experiments import common as C
from experiments.common import cli
from experiments.common import montecarlo as MC
from jaxacro import designs as D
from jaxacro import distributed as dist
from jaxacro import montecarlo as mc
from jaxacro import rollout as ro

DESIGNS = C.DESIGNS  # the default
ALL_DESIGNS = D.names()  # any row of the registry


def main(argv: list[str] | None = None) -> dict:
    parser = cli.parser("experiments.montecarlo", __doc__, params=True)
    parser.add_argument(
        "--designs",
        nargs="+",
        default=list(DESIGNS),
        choices=ALL_DESIGNS,
        metavar="NAME",
        help=f"designs (default all: {' '.join(DESIGNS)})",
    )
    parser.add_argument(
        "--n", type=int, default=MC.N_DEFAULT, help="trajectories per design and level"
    )
    parser.add_argument(
        "--u-max",
        "--umax",
        dest="umax",
        nargs="+",
        type=cli.umax,
        default=list(MC.LEVELS_DEFAULT),
        metavar="U",
        help="saturation levels [Nm] or 'none' (default: none 10)",
    )
    nonneg, success = cli.nonnegative_float, "success: ‖x(T) − x_ref(T)‖∞ ≤ RHO ‖x(0) − x_ref(0)‖∞"
    for flag, kind, default, metavar, what in (
        ("--mismatch", nonneg, 0.0, "PCT", "plant parameters off by up to ±PCT%%"),
        ("--dq-span", nonneg, 0.2, None, "relative velocity errors in ±F"),
        ("--q-span", nonneg, 0.0, None, "position errors in ±RAD"),
        ("--seed", cli.nonnegative_int, 0, None, None),
        ("--rho", cli.positive_float, ro.RHO, None, f"{success} + TOL"),
        ("--tol", nonneg, mc.DEFAULT_TOL, None, "absolute floor of the success test"),
    ):
        text = None if what is None else f"{what} (default {default:g})"
        parser.add_argument(flag, type=kind, default=default, metavar=metavar, help=text)
    parser.add_argument(
        "--n-steps",
        "--steps",
        dest="steps",
        type=cli.positive_int,
        default=ro.MONTE_CARLO.n_steps,
        help=f"RK4 steps (default {ro.MONTE_CARLO.n_steps})",
    )
    parser.add_argument(
        "--chunk", type=cli.positive_int, default=MC.CHUNK_DEFAULT, help="trajectories per batch"
    )
    parser.add_argument(
        "--no-locate",
        action="store_true",
        help="do not locate saturation switches (faster, less accurate)",
    )
    parser.add_argument(
        "--processes",
        type=int,
        default=1,
        help="local launch: split the draws over N processes (jax.distributed; "
        "docs/distributed.md for a cluster)",
    )
    cli.add_out_argument(parser)
    args = parser.parse_args(argv)
    # --- several processes (jaxacro.distributed): launch them here, or join the cluster
    if args.processes < 1:
        raise ValueError(f"--processes must be positive, got {args.processes}")
    if dist.launch_or_join(
        args.processes, "experiments.montecarlo", sys.argv[1:] if argv is None else argv
    ):
        return json.loads((Path(args.out) / "montecarlo.json").read_text())
    # ---
    if args.n < 1:
        raise ValueError(f"--n must be positive, got {args.n}")
    if not args.mismatch < 100:
        raise ValueError(f"--mismatch must be below 100 (%), got {args.mismatch}")
    if not args.dq_span < 1:
        raise ValueError(f"--dq-span must be below 1 (dq keeps its sign), got {args.dq_span}")
    params = cli.load_params(args.params)
    out = cli.out_dir(args.out, params, overwrite=args.overwrite)
    record = MC.sweep(
        out,
        params,
        args.designs,
        args.n,
        args.umax,
        args.mismatch,
        args.dq_span,
        args.q_span,
        args.seed,
        args.rho,
        args.tol,
        args.steps,
        args.chunk,
        not args.no_locate,
    )
    if not dist.is_main_process():
        return record
    for r in record["results"]:
        s = r["stats"]
        print(
            f"{r['design']:12s} u_max={r['u_max']:>5s}: success {100 * s['success_rate']:5.1f}%  "
            f"flagged {100 * s['flagged']:5.1f}%  peak τ p95 {s['peak_tau']['p95']:8.3g} Nm  "
            f"final err p50 {s['final_error']['p50']:.2e}"
        )
    print(f"wrote {out / 'montecarlo.json'} ({record['wall_s']:.0f} s)")
    return record


if __name__ == "__main__":
    cli.run(main)

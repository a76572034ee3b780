"""Closed-loop tracking of the reference step by one Table 1 design (paper Figs. 5–10, 12–14).

    python -m experiments.simulate --design NAME [--delta D1 D2] [--u-max U|none]
                                   [--params FILE] --out DIR

NAME is a design of ``jaxacro.designs`` (the paper's five: box, prism, h2-box, h2-prism,
h2-sampling). The initial state is the paper's case q(0) = q_ref(0), dq(0) = dq_ref(0)·(1 + δ)
(default δ = 0.2 0.2). The run asked for by --u-max (also spelled --umax; default 10 Nm, 'none' =
unsaturated) is the primary one; the figure overlays it with the companion run (unsaturated when
--u-max is a number, ±10 Nm when it is 'none').

Writes DIR/simulate_NAME.json — keys K, umax (null when unsaturated), t, x (4-vectors), tau,
x_ref, final_error (‖x(T) − x_ref(T)‖∞), peak_tau, flags, and for an independent re-integration
params, a, T, sigma0, delta, x0, n_steps, xi_ref (ξ_ref at t), integrator; `companion` holds
the other run — and DIR/simulate_NAME.png (τ2, q, dq against the reference).
"""

from __future__ import annotations

import argparse
import time

from experiments import common as C
from experiments.common import cli
from experiments.common import tracking as TR


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.simulate",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--design", required=True, help=f"one of {', '.join(C.DESIGNS)}")
    cli.add_delta_argument(parser, C.PAPER_DELTA)
    parser.add_argument(
        "--u-max",
        "--umax",
        dest="umax",
        default=str(C.PAPER_UMAX),
        help="saturation level [Nm] or 'none' (default 10)",
    )
    cli.add_params_argument(parser)
    parser.add_argument("--n-steps", type=cli.positive_int, default=C.SIM_N_STEPS, help="RK4 steps")
    parser.add_argument("--no-figures", action="store_true")
    cli.add_out_argument(parser)
    args = parser.parse_args(argv)
    C.check_design(args.design)
    u_max = C.parse_umax(args.umax)
    args.delta = cli.check_delta(args.delta)
    if args.n_steps < 16:
        raise ValueError(f"--n-steps must be at least 16, got {args.n_steps}")
    params = cli.load_params(args.params)
    out = cli.out_dir(args.out, params, overwrite=args.overwrite)
    t0 = time.perf_counter()
    rec = TR.simulate_design(
        params,
        args.design,
        tuple(args.delta),
        u_max,
        out,
        args.n_steps,
        figures=not args.no_figures,
    )
    print(
        f"{'run':<24}{'final ‖x−x_ref‖∞':>18}{'ratio':>8}{'peak |τ2| [Nm]':>16}"
        f"{'flags':>10}{'tracks':>8}"
    )
    for r in (rec, rec["companion"]):
        flags = ",".join(k for k, v in r["flags"].items() if v and k != "failed") or "-"
        print(
            f"{TR._label(r['umax']):<24}{r['final_error']:>18.4g}{r['error_ratio']:>8.3f}"
            f"{r['peak_tau']:>16.4g}{flags:>10}{str(r['tracks']):>8}"
        )
    print(f"wrote {out / f'simulate_{args.design}.json'} ({time.perf_counter() - t0:.1f} s)")
    return rec


if __name__ == "__main__":
    cli.run(main)

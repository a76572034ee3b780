"""The reference step at given parameters: σ(0), x(0), x(T), μ(t) ranges; docs/method.md §3.

    python -m experiments.reference [--params FILE] [--a A] [--T T] --out DIR

writes DIR/reference.json and DIR/reference.png (μ(t), q_ref, dq_ref and τ_ref over the step).
"""

from __future__ import annotations

import numpy as np

from experiments.common import cli
from experiments.common import reference_step as REF
from jaxacro import reference as R


def main(argv: list[str] | None = None) -> dict:
    parser = cli.parser("experiments.reference", __doc__, params=True)
    parser.add_argument(
        "--a", type=cli.finite_float, default=R.DEFAULT_A, help="half inter-leg angle [rad]"
    )
    parser.add_argument(
        "--T", type=cli.positive_float, default=R.DEFAULT_T, help="step duration [s]"
    )
    parser.add_argument(
        "--n-samples", type=cli.positive_int, default=279, help="μ(t) samples for the ranges"
    )
    cli.add_out_argument(parser)
    args = parser.parse_args(argv)
    if args.n_samples < 2:
        raise ValueError(f"--n-samples must be at least 2, got {args.n_samples}")
    params = cli.load_params(args.params)
    out = cli.out_dir(args.out, params, overwrite=args.overwrite)
    ref, record = REF.write(out, params, args.a, args.T, args.n_samples)
    print(f"σ(0) = {ref.sigma0:.6f}   x(0) = {np.round(np.asarray(ref.x[0]), 5)}")
    print(f"x(T) = {np.round(np.asarray(ref.x[-1]), 5)}   |τ_ref| ≤ {record['tau_peak']:.4f} Nm")
    for j in range(3):
        print(f"μ{j + 1} ∈ [{record['mu_lo'][j]:+.5f}, {record['mu_hi'][j]:+.5f}]")
    print(f"wrote {out / 'reference.json'}, {out / 'reference.png'}")
    return record


if __name__ == "__main__":
    cli.run(main)

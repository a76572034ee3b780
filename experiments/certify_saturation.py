"""Certified regions of initial errors under the torque limit, per design (docs/saturation.md).

    python -m experiments.certify_saturation [--u-max U ...] [--quick] [--designs NAME ...]
        [--design-u-max U] [--rate R] [--polytope box|prism|hull] [--cert-samples N]
        [--n-check N] [--n-mc N] [--seed S] [--no-first-order] [--params FILE] --out DIR

For each design — the Table 1 gains and two saturation-aware syntheses, ``sat-box`` and
``sat-hull`` (``jaxacro.satcert.design`` on the box / hull vertices at ±``--design-u-max`` Nm,
default 10, maximising the sector-certified δ-box) — and each torque limit U:

- two certificates on the vertices of ``--polytope`` (default hull; the decay is re-checked at
  2049 samples of μ(t) as well): ``linear`` (E inside the linear region) and ``sector`` (the
  generalised sector condition), each the ellipsoid E = {eᵀPe ≤ 1} with V̇ ≤ −rate·V that
  contains the largest δ-box |δ|∞ ≤ radius (e(0) = J δ), for the saturation model with α, β
  frozen at the reference; and the same two for the first-order model (``linear_first_order``,
  ``sector_first_order``; docs/saturation.md §2);
- the honesty check: the nonlinear saturated Acrobot simulated (RK4, 2048 steps, located
  switches) from the four box corners and points of each certified δ-ellipse (a quarter on its
  boundary), success = no flag and ‖x(T) − x_ref(T)‖∞ ≤ ‖x(0) − x_ref(0)‖∞;
- a Monte-Carlo map over the paper's δ-box ±20% for the figure.

Default (full): the seven designs, 256 checks per certificate, 1024 Monte-Carlo points (a few
minutes); ``--quick``: h2-prism and sat-box, 32 and 128, the certificates' hull from 65 μ
samples, no first-order-model certificates (well under a minute).

Writes DIR/saturation_cert.json — ``J`` (4×2) and ``designs`` → name → {``K``, ``by_u_max`` → U →
{``linear``: {``P``, ``rate``, ``radius``, …}, ``sector``: {``P``, ``rate``, ``radius``, ``G``,
``T``, …}, ``plant_check``: {``n``, ``success_rate``, …} (over the linear and sector checks),
``montecarlo``: {…}}} — and
DIR/saturation_cert.md with the tables and one δ-plane figure per design,
DIR/saturation_cert_NAME.png.

Walking (unless ``--no-walking``; docs/saturation.md §10): on the default walker's periodic gait,
for each Table 1 design that exists there, at ±``--design-u-max`` Nm, the ellipsoid certified
across the impact (in-step sector decay and Ξ Q Ξᵀ ⪯ exp(rate·T) Q; reported infeasible with the
least achievable V factor per step when no such ellipsoid exists), the first-order step-map
certificate (M Q Mᵀ ⪯ λ²Q, the torque unsaturated on Φ(t_k, 0)E), and walks of the saturated
walker from inside the certified region: the JSON key ``walking`` → {``gait`` {a, T}, ``u_max``,
``designs`` → name → {``K``, ``status``, ``impact_lambda``, ``across_impact`` {``P``, ``rate``,
``radius``, ``feasible``, …}, ``step_map`` {``P``, ``lambda``, ``radius``, …}, ``plant_check``
{``n``, ``success_rate``}}} (and ``across_impact_scheduled``, the clock-scheduled ellipsoid
E(t) across the impact), its table in the .md and DIR/saturation_cert_walking.png.
"""

from __future__ import annotations

import argparse

import numpy as np

import jaxacro  # noqa: F401  (float64)
from experiments import common as C
from experiments.common import cli
from experiments.common import saturation_cert as SC
from jaxacro import satcert as S


def _positive(name):
    def parse(s):
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {s!r}") from None
        if not (np.isfinite(v) and v > 0):
            raise argparse.ArgumentTypeError(f"{name} must be positive, got {s!r}")
        return v

    return parse


def main(argv: list[str] | None = None) -> dict:
    parser = cli.parser("experiments.certify_saturation", __doc__, params=True)
    parser.add_argument(
        "--u-max",
        nargs="+",
        type=_positive("--u-max"),
        default=[C.PAPER_UMAX],
        metavar="U",
        help="torque limits [Nm] (default 10)",
    )
    parser.add_argument(
        "--design-u-max",
        type=_positive("--design-u-max"),
        default=C.PAPER_UMAX,
        help="torque limit of the saturation-aware syntheses [Nm] (default 10)",
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="two designs, few simulations, no first-order-model certificates",
    )
    parser.add_argument(
        "--no-first-order",
        action="store_true",
        help="skip the certificates of the first-order saturation model",
    )
    parser.add_argument(
        "--designs",
        nargs="+",
        choices=SC.DESIGNS,
        metavar="NAME",
        default=None,
        help=f"designs (default all: {' '.join(SC.DESIGNS)}; quick: {' '.join(SC.QUICK_DESIGNS)})",
    )
    parser.add_argument(
        "--rate",
        type=cli.nonnegative_float,
        default=S.DEFAULT_RATE,
        help=f"stated decay rate of V [1/s] (default {S.DEFAULT_RATE:g})",
    )
    parser.add_argument(
        "--polytope",
        choices=("box", "prism", "hull"),
        default="hull",
        help="polytope of the certificates (default hull)",
    )
    parser.add_argument(
        "--cert-samples",
        type=cli.positive_int,
        default=None,
        help="μ(t) samples the certificates' polytope is built from (default 279; quick 65)",
    )
    parser.add_argument(
        "--n-check", type=cli.positive_int, default=None, help="plant checks per certificate"
    )
    parser.add_argument(
        "--n-mc", type=cli.positive_int, default=None, help="Monte-Carlo points over ±20%%"
    )
    parser.add_argument("--seed", type=cli.nonnegative_int, default=0)
    parser.add_argument(
        "--no-walking",
        action="store_true",
        help="skip the walking certificates across the impact (docs/saturation.md §10)",
    )
    parser.add_argument(
        "--step-min",
        type=cli.nonnegative_float,
        default=None,
        dest="step_min",
        help="walking part: the guard's minimum step length [m] (docs/walking.md §3; default "
        "one tenth of the gait's step length)",
    )
    cli.add_out_argument(parser)
    args = parser.parse_args(argv)
    kw = dict(SC.QUICK if args.quick else SC.FULL)
    for key in ("designs", "n_check", "n_mc", "cert_samples"):
        if getattr(args, key) is not None:
            kw[key] = getattr(args, key)
    if args.no_first_order:
        kw["first_order"] = False
    kw["designs"] = list(dict.fromkeys(kw["designs"]))
    if kw["cert_samples"] < 4:
        raise ValueError(f"--cert-samples must be at least 4, got {kw['cert_samples']}")
    if kw["n_check"] < 4 or kw["n_mc"] < 1:
        raise ValueError("--n-check must be at least 4 (the box corners) and --n-mc positive")
    if not (np.isfinite(args.rate) and args.rate >= 0):
        raise ValueError(f"--rate must be finite and non-negative, got {args.rate}")
    params = cli.load_params(args.params)
    out = cli.out_dir(args.out, params, overwrite=args.overwrite)
    record, _ = SC.write(
        out,
        params,
        u_max=list(dict.fromkeys(args.u_max)),
        design_u_max=args.design_u_max,
        rate=args.rate,
        polytope=args.polytope,
        seed=args.seed,
        walking=not args.no_walking,
        step_min=args.step_min,
        **kw,
    )
    print(f"wrote {out / 'saturation_cert.json'} ({record['wall_s']:.0f} s)")
    return record


if __name__ == "__main__":
    cli.run(main)

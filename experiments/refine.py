"""Certified vs tuned gains: gradient refinement of the H2 gains that stays certified.

    python -m experiments.refine [--start h2-sampling|h2-prism|h2-box|all] [--polytope hull]
                                 [--iterations N] [--quick] [--params FILE]
                                 [--certify-saturation U [--region R]]
                                 [--objective step|walking] [--walk-steps K] --out DIR

docs/method.md §9. For each start, :func:`jaxacro.refine.refine` reduces a smooth peak torque
(plus a tracking term) over a training batch of initial errors by projected Adam through the
rollout, every iterate certified on the vertices of ``--polytope``. Start and tuned gains are
then compared on a separate held-out batch (another seed, the same distribution: velocity errors
δ ~ U[±20%]²), unsaturated and with ±u_max (10 Nm) saturation. Default: all three starts, 60
iterations, 64 training and 256 held-out cases (about 3 min on 2 cores); ``--quick``:
h2-sampling only, 30 iterations, 32 and 128 cases (about 45 s). Every default is a preset
(``experiments.common.refine.STUDY``, ``STUDY_QUICK``; the library's ``RefineConfig``,
``LossConfig``), the settings of the published comparison. ``--steps`` and ``--umax`` are older
spellings of ``--iterations`` and ``--u-max``. Writes DIR/refine.json (``start``, ``tuned``,
``history`` of the main start; ``starts`` with the same for every start) and DIR/refine.md with
the comparison tables and figures.

With ``--certify-saturation U`` every iterate also keeps a saturation certificate
(docs/saturation.md §9): the projection SDP gets the constraints that the δ-box |δ|∞ ≤ R
(``--region``, default 0.2) lies in a sector-certified ellipsoid at ±U Nm, and each iterate is
re-checked with numpy (``satcert.check``, ``lmi.certify``). The projector then starts from the
start gain's sector certificate (``satcert.certify_sector``); where R exceeds its radius (the
largest box certifiable with the start gain), the refinement is tuned at that radius instead, and
the saturation-aware synthesis's radius (the largest for any linear gain) is reported too.
New keys: ``saturation_certificate`` (main start) and ``starts → name → saturation_certificate``.

With ``--objective walking`` (default ``step``: the outputs above, unchanged), the study above
runs and then the walking objective (docs/walking.md §10): gains designed on the walker's gait
are refined by projected Adam through the multi-step hybrid rollout (peak torque over the first
``--walk-steps`` steps, default 4, plus the error after them), every iterate certified on the
gait's ``--polytope``; start and tuned gain are compared on held-out walking starts (δ ~ U[±20%]²,
seed + 1), unsaturated and at ±u_max: steps survived, walk rate, peak torque per step, error
after k steps, Poincaré ρ. New key ``walking`` in refine.json (every other key kept) and a section
of refine.md. Sizes: ``experiments.common.refine.WALK_STUDY`` (``WALK_STUDY_QUICK`` with
``--quick``); ``--iterations``, ``--train``, ``--heldout`` and ``--start`` apply to both
objectives when given.

Success criterion (docs/method.md §7): no failure flag (singular, non-finite, fell) and
‖x(T) − x_ref(T)‖∞ ≤ ρ‖x(0) − x_ref(0)‖∞, ρ = 1 (``--rho``). The peak torque of a case is
max_t |τ2(t)| up to a failure (after it the rollout holds a frozen state).
``lowest_saturation``: the smallest u_max such that every held-out case succeeds at every level
above it (geometric grid up to the unsaturated peak, then bisection; null if the unsaturated
batch does not succeed everywhere).
"""

from __future__ import annotations

import argparse

from experiments.common import cli
from experiments.common import refine as RFS
from experiments.common import refine_walking as RFW
from jaxacro import refine as RF
from jaxacro import walking as Wk

STARTS = RFS.STUDY.starts
_CFG, _LOSS, _ST, _QUICK = RF.RefineConfig(), RF.LossConfig(), RFS.STUDY, RFS.STUDY_QUICK


def parse_args(argv=None) -> argparse.Namespace:
    """The command line, defaults from the library; ``--quick`` fills the unset sizes."""
    ap = argparse.ArgumentParser(
        prog="python -m experiments.refine", description=__doc__.split("\n")[0]
    )
    ap.add_argument(
        "--start",
        default=None,
        choices=list(STARTS) + ["all"],
        help="start design (default: all; with --quick: h2-sampling)",
    )
    ap.add_argument("--polytope", default=_ST.polytope, choices=["hull", "prism", "box"])
    ap.add_argument(
        "--iterations",
        "--steps",
        dest="iterations",
        type=int,
        default=None,
        help=f"projected-Adam iterations (default {_ST.steps}; quick {_QUICK.steps})",
    )
    ap.add_argument(
        "--quick",
        action="store_true",
        help=f"h2-sampling only, {_QUICK.steps} iterations, {_QUICK.n_train} training and "
        f"{_QUICK.n_heldout} held-out cases",
    )
    ap.add_argument(
        "--train",
        type=cli.positive_int,
        default=None,
        help=f"training batch (default {_ST.n_train}; quick {_QUICK.n_train})",
    )
    ap.add_argument(
        "--heldout",
        type=cli.positive_int,
        default=None,
        help=f"held-out batch (default {_ST.n_heldout}; quick {_QUICK.n_heldout})",
    )
    ap.add_argument(
        "--seed", type=cli.nonnegative_int, default=_ST.seed, help="training seed; held-out seed+1"
    )
    ap.add_argument("--lr", type=cli.positive_float, default=_CFG.lr)
    ap.add_argument("--w-track", type=cli.nonnegative_float, default=_LOSS.w_track, dest="w_track")
    ap.add_argument(
        "--temp", type=cli.positive_float, default=_LOSS.temp, help="smooth-max temperature [Nm]"
    )
    ap.add_argument(
        "--margin",
        type=cli.nonnegative_float,
        default=_ST.margin,
        help="decay-rate margin γ [1/s]",
    )
    ap.add_argument("--u-max", "--umax", type=cli.positive_float, default=_ST.u_max, dest="u_max")
    ap.add_argument(
        "--rho",
        type=cli.positive_float,
        default=_ST.rho,
        help="success: ‖x(T) − x_ref(T)‖∞ ≤ ρ‖x(0) − x_ref(0)‖∞ (docs/method.md §7)",
    )
    ap.add_argument(
        "--print-every", type=cli.positive_int, default=_CFG.print_every, dest="print_every"
    )
    ap.add_argument(
        "--certify-saturation",
        type=cli.positive_float,
        default=None,
        dest="certify_saturation",
        metavar="U",
        help="keep a sector certificate at ±U Nm for the δ-box of radius --region at every "
        "iterate (docs/saturation.md §9)",
    )
    ap.add_argument(
        "--region",
        type=cli.positive_float,
        default=None,
        metavar="R",
        help=f"δ-box radius to certify (default {_ST.delta_bound}; needs --certify-saturation)",
    )
    ap.add_argument(
        "--objective",
        choices=["step", "walking"],
        default="step",
        help="step: the single-step study (refine.json as before); walking: that study, then "
        "the walking objective over the first --walk-steps steps (refine.json key 'walking', "
        "docs/walking.md §10)",
    )
    ap.add_argument(
        "--walk-steps",
        type=cli.positive_int,
        default=RFW.WALK_STEPS,
        dest="walk_steps",
        help=f"steps in the walking loss (default {RFW.WALK_STEPS})",
    )
    ap.add_argument(
        "--step-min",
        type=cli.nonnegative_float,
        default=None,
        dest="step_min",
        help="walking objective: the guard's minimum step length [m] (docs/walking.md §3; "
        "default one tenth of the gait's step length)",
    )
    ap.add_argument(
        "--walk-w-track",
        type=cli.nonnegative_float,
        default=Wk.WalkLossConfig().loss.w_track,
        dest="w_track_walk",
        help="weight of the error after the walking loss's steps",
    )
    cli.add_out_argument(ap)
    cli.add_params_argument(ap)
    args = ap.parse_args(argv)
    if args.walk_steps > RFW.EVAL_STEPS[args.quick]:
        ap.error(
            f"--walk-steps {args.walk_steps} exceeds the {RFW.EVAL_STEPS[args.quick]} held-out "
            "steps"
        )
    wbase = RFS.WALK_STUDY_QUICK if args.quick else RFS.WALK_STUDY
    args.walk = wbase._replace(
        starts=(
            wbase.starts
            if args.start is None
            else (STARTS if args.start == "all" else (args.start,))
        ),
        n_train=wbase.n_train if args.train is None else args.train,
        n_heldout=wbase.n_heldout if args.heldout is None else args.heldout,
        steps=wbase.steps if args.iterations is None else args.iterations,
    )
    if args.region is not None and args.certify_saturation is None:
        ap.error("--region needs --certify-saturation U")
    if args.certify_saturation is not None and args.region is None:
        args.region = _ST.delta_bound
    base = _QUICK if args.quick else _ST
    if args.iterations is None:
        args.iterations = base.steps
    if args.start is None:
        args.start = "all" if not args.quick else base.starts[0]
    args.train = base.n_train if args.train is None else args.train
    args.heldout = base.n_heldout if args.heldout is None else args.heldout
    return args


def main(argv=None):
    args = parse_args(argv)
    if args.iterations < 0:
        raise ValueError(f"--iterations (--steps) must be >= 0, got {args.iterations}")
    if args.heldout < RFS.N_TRACES:
        raise ValueError(
            f"--heldout must be at least {RFS.N_TRACES} (the traces figure), got {args.heldout}"
        )
    starts = STARTS if args.start == "all" else (args.start,)
    starts = tuple(sorted(starts, key=lambda n: n != "h2-sampling"))  # the main start first
    st = RFS.StudyConfig(
        starts=starts,
        polytope=args.polytope,
        margin=args.margin,
        n_train=args.train,
        n_heldout=args.heldout,
        seed=args.seed,
        u_max=args.u_max,
        rho=args.rho,
        steps=args.iterations,
    )
    cfg = RF.RefineConfig(steps=args.iterations, lr=args.lr, print_every=args.print_every)
    loss_cfg = RF.LossConfig(w_track=args.w_track, temp=args.temp)
    params = cli.load_params(args.params)
    out = cli.out_dir(args.out, params, overwrite=args.overwrite)
    sat = None if args.certify_saturation is None else (args.certify_saturation, args.region)
    doc = RFS.study(out, params, st, cfg, loss_cfg, args.quick, saturation=sat)
    if args.objective == "step":
        return doc
    wst = args.walk._replace(
        polytope=args.polytope, margin=args.margin, seed=args.seed, u_max=args.u_max
    )
    wdoc, lines = RFW.study(
        out,
        wst,
        cfg._replace(steps=wst.steps),
        RFW.loss_config(args.walk_steps, args.w_track_walk, args.temp, args.step_min),
        args.quick,
    )
    return RFW.add_to(out, doc, wdoc, lines)


if __name__ == "__main__":
    cli.run(main)

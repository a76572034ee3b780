"""The studies behind ``experiments.simulate`` and ``experiments.figures``: one design on the
paper's case with and without saturation (paper Figs. 5–10, 12–14), the singular set (Fig. 2)
and the walking animation (Fig. 15). docs/method.md §7, §8."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from experiments import common as C
from experiments.common import cli
from jaxacro import plotting


def _label(u_max):
    return "unsaturated" if u_max is None else f"saturated ±{u_max:g} Nm"


def simulate_design(
    params,
    name: str,
    delta=C.PAPER_DELTA,
    u_max=C.PAPER_UMAX,
    out: Path | None = None,
    n_steps: int = C.SIM_N_STEPS,
    figures: bool = True,
    gains_dir: Path | None = None,
) -> dict:
    """Runs design NAME (primary run at u_max, companion run) and writes JSON + figure."""
    C.check_design(name)
    ref = C.reference(params)
    K = C.gain(params, name, gains_dir if gains_dir is not None else out)
    companion_u = None if u_max is not None else C.PAPER_UMAX
    tr = C.simulate(params, ref, K, delta, u_max, n_steps)
    tr2 = C.simulate(params, ref, K, delta, companion_u, n_steps)
    t = np.asarray(tr.t)
    x_ref = C.reference_on(ref, t)
    rec = {
        "design": name,
        "K": K,
        **C.run_record(tr, x_ref, u_max),
        "t": t,
        "x_ref": x_ref,
        "xi_ref": C.xi_reference_on(ref, t),
        "delta": list(map(float, delta)),
        "x0": np.asarray(tr.x[0]),
        "params": params.to_dict(),
        "a": ref.a,
        "T": ref.T,
        "sigma0": ref.sigma0,
        "n_steps": n_steps,
        "integrator": "fixed-step RK4 on [0, T], reference at every stage time, "
        "steps containing a saturation switch split at the located switch",
        "control_law": "tau = clip((K @ (to_xi(x) - xi_ref(t)) - beta(x)) / alpha(x), "
        "-umax, umax); e = xi - xi_ref, u = K e",
        "success_criterion": f"no flag and final_error <= {C.RHO:g} * initial_error",
        "companion": C.run_record(tr2, x_ref, companion_u),
    }
    if out is not None:
        out = Path(out)
        cli.write_json(out / f"simulate_{name}.json", rec)
        if figures:
            runs = []
            for r, u in ((tr, u_max), (tr2, companion_u)):
                runs.append(
                    plotting.Run(
                        label=_label(u) + (" (FAILED: flag)" if bool(r.flags.failed) else ""),
                        kind="unsaturated" if u is None else "saturated",
                        t=t,
                        x=np.asarray(r.x),
                        tau=np.asarray(r.tau),
                        failed_at=C.failed_at(r),
                    )
                )
            runs.sort(key=lambda r: r.kind != "unsaturated")
            title = (
                f"{name}: K = ({', '.join(f'{k:.4g}' for k in K)}), "
                f"δ = ({delta[0]:g}, {delta[1]:g})"
            )
            with cli.atomic(out / f"simulate_{name}.png") as tmp:
                plotting.tracking_figure(t, x_ref, C.reference_torque_on(ref, t), runs, title, tmp)
    return rec


def make_figures(
    params,
    name: str = "h2-sampling",
    delta=C.PAPER_DELTA,
    u_max=C.PAPER_UMAX,
    out=None,
    n_frames: int = 60,
    gains_dir=None,
    n_steps: int = C.SIM_N_STEPS,
) -> list:
    ref = C.reference(params)
    K = C.gain(params, name, gains_dir if gains_dir is not None else out)
    tr_u = C.simulate(params, ref, K, delta, None, n_steps)
    tr_s = C.simulate(params, ref, K, delta, u_max, n_steps)
    x_ref = np.asarray(ref.x)
    u_txt = "unsaturated" if u_max is None else f"±{u_max:g} Nm"
    paths = [
        ("reference step", x_ref[:, :2], dict(color="k", lw=3)),
        (f"{name}, unsaturated", np.asarray(tr_u.x)[:, :2], dict(color="tab:blue", lw=1.5)),
        (f"{name}, {u_txt}", np.asarray(tr_s.x)[:, :2], dict(color="tab:orange", lw=1.5)),
    ]
    f2, f15 = Path(out) / "fig2_singular_set.png", Path(out) / "fig15_walking.gif"
    with cli.atomic(f2) as tmp:
        plotting.singular_set_figure(params, paths, tmp)
    t = np.asarray(tr_s.t)
    title = f"{name}, {u_txt}, δ = ({delta[0]:g}, {delta[1]:g}): actual vs reference"
    with cli.atomic(f15) as tmp:
        plotting.walking_animation(
            params,
            t,
            np.asarray(tr_s.x),
            C.reference_on(ref, t),
            tmp,
            title=title,
            n_frames=n_frames,
        )
    return [f2, f15]

"""The study behind ``experiments.reference``: the reference step's record and figure
(docs/method.md §3, §4)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from experiments import common as C  # noqa: E402
from experiments.common import cli  # noqa: E402
from jaxacro import reference as R  # noqa: E402
from jaxacro.model import Params  # noqa: E402


def summarise(ref: R.Reference, n_samples: int = 279) -> dict:
    """The reference.json record of a step."""
    _, mu = R.mu_samples(ref, n_samples)
    return {
        "params": ref.params.to_dict(),
        "a": ref.a,
        "T": ref.T,
        "sigma0": ref.sigma0,
        "x0": np.asarray(ref.x[0]),
        "xT": np.asarray(ref.x[-1]),
        "mu_lo": mu.min(axis=0),
        "mu_hi": mu.max(axis=0),
        "tau_peak": float(np.max(np.abs(ref.tau))),
        "n_steps": int(ref.t.shape[0] - 1),
    }


def plot_reference(ref: R.Reference, path, n_samples: int = 279) -> None:
    t_mu, mu = R.mu_samples(ref, n_samples)
    t = np.asarray(ref.t)
    x = np.asarray(ref.x)
    fig, axes = plt.subplots(2, 2, figsize=(10, 7), constrained_layout=True)
    ax = axes[0, 0]
    for j, name in enumerate(("μ1", "μ2", "μ3")):
        ax.plot(t_mu, mu[:, j], label=name)
    ax.set(title="μ(t) along the step", xlabel="t [s]", ylabel="μ")
    ax.legend()
    ax = axes[0, 1]
    ax.plot(t, x[:, 0], label="q1 (stance leg)")
    ax.plot(t, x[:, 1], label="q2 (hip)")
    ax.set(title="reference configuration", xlabel="t [s]", ylabel="angle [rad]")
    ax.legend()
    ax = axes[1, 0]
    ax.plot(t, x[:, 2], label="dq1")
    ax.plot(t, x[:, 3], label="dq2")
    ax.set(title="reference velocities", xlabel="t [s]", ylabel="angular velocity [rad/s]")
    ax.legend()
    ax = axes[1, 1]
    ax.plot(t, np.asarray(ref.tau), color="k")
    ax.set(title="pseudo-passive torque τ2 = −β/α", xlabel="t [s]", ylabel="τ2 [Nm]")
    for a in axes.flat:
        a.grid(alpha=0.3)
    fig.suptitle(
        f"Pseudo-passive step: a = {ref.a:.4f} rad, T = {ref.T:.4f} s, σ(0) = {ref.sigma0:.5f}"
    )
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write(
    out: Path, params: Params, a: float = R.DEFAULT_A, T: float = R.DEFAULT_T, n_samples: int = 279
) -> tuple[R.Reference, dict]:
    """Build the step and write DIR/reference.json and DIR/reference.png."""
    out = Path(out)
    ref = C.reference(params, a, T)  # R.pseudo_passive_step(params, a, T), once per process
    record = summarise(ref, n_samples)
    cli.write_json(out / "reference.json", record)
    with cli.atomic(out / "reference.png") as tmp:
        plot_reference(ref, tmp, n_samples)
    return ref, record

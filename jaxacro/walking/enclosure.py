"""Validated enclosures of the walker's closed loop over (part of) one step of the gait, within
the step (no guard, no impact yet); docs/validated.md §4.

The steps follow the gait's grid: ξ_ref is a different cubic on each cell of it (the field is
smooth within a cell, only C¹ in t across cells), so each cell is split into ``substeps``
validated steps of ``jaxacro.flow`` on the field of ``walking.closedloop``.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np

from .. import flow
from .. import interval as iv
from .. import validate as V
from ..errors import InputError
from . import closedloop as CL
from .gait import Gait

__all__ = ["FlowEnclosure", "delta_box", "enclose"]


class FlowEnclosure(NamedTuple):
    """Validated enclosures at the ends of the gait cells.

    t: 0 and the cell end times reached (floats, (m,)); boxes: the box hulls of the sets there
    (Interval (m, 4)); final: the last :class:`flow.Set`; halvings: step halvings over the run;
    remainder_width: the widest Taylor remainder term; seconds: wall time; failed_at: None when
    every cell was covered, else the start time of the step whose a-priori enclosure failed
    (the results stop at the cell before it); first_order_steps: steps of order > 1 that fell
    back to first order (the clip's kink on the set).
    """

    t: np.ndarray
    boxes: iv.Interval
    final: flow.Set
    halvings: int
    remainder_width: float
    seconds: float
    failed_at: float | None
    first_order_steps: int

    @property
    def widths(self) -> np.ndarray:
        """The widths of the boxes, (m, 4)."""
        return iv.width(self.boxes)


def delta_box(g: Gait, r: float) -> iv.Interval:
    """The post-impact starts x(0) = (q_ref(0), dq_ref(0)(1 + δ)), |δ|∞ ≤ r, as a box (4,)."""
    r = V.number("r", r, nonneg=True)
    x0 = np.asarray(g.x0, dtype=np.float64)
    dq = iv.point(x0[2:]) * (1.0 + iv.Interval(-r, r))
    return iv.stack([iv.point(x0[0]), iv.point(x0[1]), dq[0], dq[1]])


def enclose(
    g: Gait,
    K,
    u_max,
    x0: iv.Interval,
    *,
    n_cells: int | None = None,
    substeps: int = 1,
    order: int = 6,
) -> FlowEnclosure:
    """Encloses every closed-loop trajectory from the box x0 at t = 0 over the first n_cells
    cells of the gait's grid (None: the whole step, T); docs/validated.md §4.

    Args:
      g: the gait; K: gain (4,); u_max: torque limit [Nm] or None.
      x0: the initial box, an Interval (4,).
      n_cells: cells to cover; substeps: validated steps per cell (a power of 2, so that the
        step times are exact); order: the Taylor order of ``flow.step`` (6, one step a cell: the
        setting of the measurements in docs/validated.md §4).
    Returns:
      A :class:`FlowEnclosure`; when no a-priori enclosure is found even after halving the step
      (the set grew too wide), it covers the cells before and names the time (``failed_at``).
    Raises:
      InputError: bad arguments.
    """
    d = CL.field_data(g, K, u_max, intervals=True)
    n_cells = g.n_step if n_cells is None else V.count("n_cells", n_cells)
    substeps = V.count("substeps", substeps)
    order = V.count("order", order)
    if substeps & (substeps - 1):
        raise InputError(f"substeps must be a power of 2, got {substeps}")
    V.instance("x0", x0, iv.Interval)
    if x0.shape != (4,):
        raise InputError(f"x0 must be an Interval of shape (4,), got {x0.shape}")
    start = time.perf_counter()
    s = flow.initial_set(x0)
    hg = iv.point(d.h_g)
    h = hg * (1.0 / substeps)
    ts, boxes, halvings, rem, failed_at, n_first = [], [flow.box(s)], 0, 0.0, None, 0
    for cell in range(n_cells):

        def fn(ops, x, t, cell=cell):
            return CL.field(ops, d, x, t, cell)[0]

        try:
            for j in range(substeps):
                s, info = flow.step(fn, s, hg * (cell + j / substeps), h, order)
                halvings += info.halvings
                n_first += info.first_order
                rem = max(rem, info.remainder_width)
        except flow.EnclosureError:
            failed_at = (cell + j / substeps) * d.h_g
            break
        ts.append((cell + 1) * d.h_g)
        boxes.append(flow.box(s))
    return FlowEnclosure(
        t=np.asarray([0.0, *ts]),
        boxes=iv.stack(boxes),
        final=s,
        halvings=halvings,
        remainder_width=rem,
        seconds=time.perf_counter() - start,
        failed_at=failed_at,
        first_order_steps=n_first,
    )

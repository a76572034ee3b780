"""jaxacro: certified (LMI) and differentiable (JAX) control of the walking Acrobot.

Reproduces and extends M. Anderle, S. Čelikovský, D. Henrion, J. Zikmund, "Advanced LMI based
analysis and design for Acrobot walking", Int. J. Control 83(8), 2010.

Modules, one idea each (the method: docs/method.md, docs/walking.md, docs/saturation.md):
``model`` (the Acrobot), ``coords`` (ξ = T(x), α, β), ``reference`` (the pseudo-passive step),
``errordyn`` (μ(t), A(μ)), ``polytopes`` and ``lmi`` (LMI designs and certificates),
``projection`` (the map back onto the certified set), ``designs`` (the design registry),
``activeset`` (vertex LMIs by working set), ``satcert`` (certificates under the torque limit),
``grids`` (node times, equidistribution), ``integrators`` and ``rollout`` (the batched closed
loop), ``montecarlo``
(robustness sweeps), ``distributed`` (sweeps over processes), ``refine`` (certified gradient
refinement), ``walking`` (the two-leg walker, a subpackage: its parameters, heel-strike,
periodic gait, return map, the multi-step rollout, the walking study's sweep and its
certificates), ``errors`` (the exception hierarchy) and ``fastmath`` (vectorisable float64
sin/cos/arctan).
``jaxacro.plotting`` (matplotlib) is not imported here.

Importing jaxacro turns on float64 in JAX (gains reach 1e5 and LMI margins are small).
"""

import importlib as _importlib
import sys as _sys

import jax

jax.config.update("jax_enable_x64", True)

from . import activeset as activeset  # noqa: E402
from . import coords as coords  # noqa: E402
from . import designs as designs  # noqa: E402
from . import distributed as distributed  # noqa: E402
from . import errordyn as errordyn  # noqa: E402
from . import errors as errors  # noqa: E402
from . import fastmath as fastmath  # noqa: E402
from . import integrators as integrators  # noqa: E402
from . import lmi as lmi  # noqa: E402
from . import model as model  # noqa: E402
from . import montecarlo as montecarlo  # noqa: E402
from . import polytopes as polytopes  # noqa: E402
from . import projection as projection  # noqa: E402
from . import reference as reference  # noqa: E402
from . import refine as refine  # noqa: E402
from . import rollout as rollout  # noqa: E402
from . import satcert as satcert  # noqa: E402
from . import saturation as saturation  # noqa: E402
from . import walking as walking  # noqa: E402
from .errors import JaxacroError as JaxacroError  # noqa: E402
from .lmi import Certificate as Certificate  # noqa: E402
from .lmi import LMIResult as LMIResult  # noqa: E402
from .lmi import certify as certify  # noqa: E402
from .model import DEFAULT_PARAMS as DEFAULT_PARAMS  # noqa: E402
from .model import Params as Params  # noqa: E402
from .reference import Reference as Reference  # noqa: E402
from .reference import pseudo_passive_step as pseudo_passive_step  # noqa: E402
from .rollout import Trajectory as Trajectory  # noqa: E402
from .rollout import rollout_batch as rollout_batch  # noqa: E402
from .walking import gait as gait  # noqa: E402
from .walking import impact as impact  # noqa: E402
from .walking import poincare as poincare  # noqa: E402
from .walking import walker as walker  # noqa: E402

# The walking modules moved into jaxacro.walking; for a release their old paths name the same
# module objects (``from jaxacro import gait``, ``import jaxacro.hybrid``, privates included).
_MOVED = {
    "cycle": "cycle",
    "disturbances": "disturbances",
    "evidence": "evidence",
    "gait": "gait",
    "hybrid": "kernel",
    "impact": "impact",
    "poincare": "poincare",
    "sampled": "sampled",
    "walker": "walker",
}
for _old, _new in _MOVED.items():
    _m = _importlib.import_module(f"{__name__}.walking.{_new}")
    _sys.modules[f"{__name__}.{_old}"] = globals()[_old] = _m
del _old, _new, _m

# The projectors moved into jaxacro.projection; for a release their old homes name them too
# (``from jaxacro.lmi import Projector``, ``activeset.ActiveSetProjector``). Set here, where
# every module is loaded, so that no module imports the one built on it.
for _name in ("Projector", "Projection", "POLISH_BELOW", "ExtraConstraints"):
    setattr(lmi, _name, getattr(projection, _name))
activeset.ActiveSetProjector = projection.ActiveSetProjector
del _name

__version__ = "0.1.0"

__all__ = [
    "Certificate",
    "DEFAULT_PARAMS",
    "JaxacroError",
    "LMIResult",
    "Params",
    "Reference",
    "Trajectory",
    "activeset",
    "certify",
    "coords",
    "designs",
    "distributed",
    "errordyn",
    "errors",
    "fastmath",
    "gait",
    "impact",
    "integrators",
    "lmi",
    "model",
    "montecarlo",
    "poincare",
    "polytopes",
    "projection",
    "pseudo_passive_step",
    "reference",
    "refine",
    "rollout",
    "rollout_batch",
    "satcert",
    "saturation",
    "walker",
    "walking",
]

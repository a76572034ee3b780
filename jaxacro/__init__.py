"""jaxacro: certified (LMI) and differentiable (JAX) control of the walking Acrobot.

Reproduces and extends M. Anderle, S. Čelikovský, D. Henrion, J. Zikmund, "Advanced LMI based
analysis and design for Acrobot walking", Int. J. Control 83(8), 2010.

Importing jaxacro turns on float64 in JAX (gains reach 1e5 and LMI margins are small).
"""

import jax

jax.config.update("jax_enable_x64", True)

from . import coords as coords  # noqa: E402
from . import errordyn as errordyn  # noqa: E402
from . import model as model  # noqa: E402
from . import reference as reference  # noqa: E402
from .model import DEFAULT_PARAMS as DEFAULT_PARAMS  # noqa: E402
from .model import Params as Params  # noqa: E402
from .reference import Reference as Reference  # noqa: E402
from .reference import pseudo_passive_step as pseudo_passive_step  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "DEFAULT_PARAMS",
    "Params",
    "Reference",
    "coords",
    "errordyn",
    "model",
    "pseudo_passive_step",
    "reference",
]

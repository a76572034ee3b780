"""jaxacro: certified (LMI) and differentiable (JAX) control of the walking Acrobot.

Reproduces and extends M. Anderle, S. Čelikovský, D. Henrion, J. Zikmund, "Advanced LMI based
analysis and design for Acrobot walking", Int. J. Control 83(8), 2010.
"""

import jax

# Gains reach 1e5 and LMI margins are small: float64 throughout.
jax.config.update("jax_enable_x64", True)

from . import coords, errordyn, model  # noqa: E402
from .model import DEFAULT_PARAMS as DEFAULT_PARAMS  # noqa: E402
from .model import Params as Params  # noqa: E402

__version__ = "0.1.0"

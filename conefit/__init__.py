"""conefit: differentiable ray-cone intersection, rendering and cone fitting in JAX."""

import importlib.metadata

from ._cone import Cone as Cone


__version__ = importlib.metadata.version("conefit")

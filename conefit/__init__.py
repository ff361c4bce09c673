"""conefit: differentiable ray-cone intersection, rendering and cone fitting in JAX."""

import importlib.metadata

from ._camera import Camera as Camera
from ._cone import Cone as Cone
from ._intersect import Hit as Hit, intersect as intersect


__version__ = importlib.metadata.version("conefit")

"""conefit: differentiable ray-cone intersection, rendering and cone fitting in JAX."""

import importlib.metadata

from ._batch import fit_depth_batch as fit_depth_batch
from ._camera import Camera as Camera
from ._cone import Cone as Cone
from ._fit import fit_depth as fit_depth
from ._fit_masks import fit_masks as fit_masks
from ._intersect import Hit as Hit
from ._intersect import intersect as intersect
from ._jit_cache import clear_when_maps_run_out as clear_when_maps_run_out
from ._render import render_depth as render_depth
from ._render import render_mask as render_mask
from ._render import render_soft_mask as render_soft_mask
from ._result import FIELDS as FIELDS
from ._result import RESULTS as RESULTS
from ._result import FitDetails as FitDetails
from ._result import FitResult as FitResult

__version__ = importlib.metadata.version("conefit")

"""The parameterisation the fitters solve in: `Model`, from a parameter vector to a `Cone`.

Apex V, unit axis u (a tangent-plane update u = normalise(u0 + B delta)), log tan(alpha) =
log(r / h) and log h. Depth determines the first three; where the cap is hidden, sliding the
base along the infinite cone changes no interior depth, so only the silhouette fixes h. In
base/axis/height/radius coordinates that slide is a curved valley that mixes four parameters;
here it is one coordinate. No gauge freedom is left (the axis has two degrees of freedom, h
and r are positive by construction).
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._cone import Cone


class Free(NamedTuple):
    """Which of the Cone's fields a fit moves, in the Cone's field order."""

    base: bool
    axis: bool
    height: bool
    radius: bool

    @classmethod
    def without(cls, fixed) -> Free:
        """Every field free but those named in `fixed`."""
        return cls(*(f not in fixed for f in ("base", "axis", "height", "radius")))

    @property
    def size(self) -> int:
        """The length of the solver's parameter vector (`Model`)."""
        return 3 * self.base + 2 * self.axis + self.height + self.radius


def tangent_basis(u):
    """Two unit vectors orthogonal to the unit vector `u` and to each other."""
    helper = jnp.where(
        jnp.abs(u[0]) < 0.9, jnp.array([1.0, 0, 0], u.dtype), jnp.array([0, 1.0, 0], u.dtype)
    )
    e1 = jnp.cross(u, helper)
    e1 = e1 / jnp.linalg.norm(e1)
    return jnp.stack([e1, jnp.cross(u, e1)], axis=1)  # (3, 2)


class Model(eqx.Module):
    """The map from the solver's parameter vector to a Cone, with fixed fields held.

    Parameter vector (free entries only, in this order): apex (3) unless `base` is fixed,
    delta (2) unless `axis` is fixed, log(r / h) unless `radius` is fixed, log h unless
    `height` is fixed. With `base` fixed the apex follows as base + h u.
    """

    init: Cone
    basis: Float[Array, "3 2"]
    free: Free = eqx.field(static=True)

    @property
    def size(self) -> int:
        """The length of the parameter vector."""
        return self.free.size

    def initial(self, dtype) -> Array:
        """The parameter vector of `init`, in `dtype`."""
        c = self.init
        parts = []
        if self.free.base:
            parts.append(c.apex)
        if self.free.axis:
            parts.append(jnp.zeros(2))
        if self.free.radius:
            parts.append(jnp.log(c.radius / c.height)[None])
        if self.free.height:
            parts.append(jnp.log(c.height)[None])
        return jnp.concatenate([jnp.asarray(p, dtype).reshape(-1) for p in parts])

    def cone(self, theta, dtype) -> Cone:
        """The Cone of the parameter vector `theta`, computed in `dtype`."""
        c = jax.tree.map(lambda x: jnp.asarray(x, dtype), self.init)
        theta = theta.astype(dtype)
        i = 0
        if self.free.base:
            apex = theta[0:3]
            i = 3
        if self.free.axis:
            u = c.direction + self.basis.astype(dtype) @ theta[i : i + 2]
            u = u / jnp.linalg.norm(u)
            i += 2
        else:
            u = c.direction
        if self.free.radius:
            log_ratio = theta[i]
            i += 1
        if self.free.height:
            h = jnp.exp(theta[i])
        else:
            h = c.height
        r = h * jnp.exp(log_ratio) if self.free.radius else c.radius
        base = apex - h * u if self.free.base else c.base
        return make_cone(base, u, h, r)


def make_cone(base, axis, height, radius) -> Cone:
    """A Cone without `Cone.__init__`'s checks and casts (inside a trace these are tracers)."""
    cone = object.__new__(Cone)
    object.__setattr__(cone, "base", base)
    object.__setattr__(cone, "axis", axis)
    object.__setattr__(cone, "height", height)
    object.__setattr__(cone, "radius", radius)
    return cone


def flat_fields(Jc) -> np.ndarray:
    """A `cone_jacobian` as one (8, parameters) matrix: base, axis, height, radius."""
    return np.concatenate(
        [
            np.asarray(x, np.float64).reshape(-1, np.shape(x)[-1])
            for x in (Jc.base, Jc.axis, Jc.height, Jc.radius)
        ]
    )

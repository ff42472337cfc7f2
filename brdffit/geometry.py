"""Local shading frame: the quantities every model reads, computed once.

Convention (used everywhere in brdffit): unit directions in the local frame
with normal z, tangent x, bitangent y; ``wi`` points toward the light, ``wo``
toward the viewer; ``h = normalize(wi + wo)``.  Models return the BRDF in
1/sr without the cosine factor, and 0 below the horizon.

Below the horizon the directions are replaced by the normal before any model
arithmetic runs (double-where), so masked lanes never produce NaN values or
gradients.  Cosines used as denominators are clamped at ``COS_MIN`` so that
directions a hair above the horizon stay finite in float32 as well.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from .safe import safe_sqrt

#: Floor of the cosines that appear in denominators (theta = 89.99999 deg).
COS_MIN = 1e-7


class Local(NamedTuple):
    """Directions and derived quantities, one array per component (struct of arrays)."""

    ix: jnp.ndarray
    iy: jnp.ndarray
    iz: jnp.ndarray
    ox: jnp.ndarray
    oy: jnp.ndarray
    oz: jnp.ndarray
    ci: jnp.ndarray  #: n.wi, clamped to >= COS_MIN
    co: jnp.ndarray  #: n.wo, clamped to >= COS_MIN
    hx: jnp.ndarray
    hy: jnp.ndarray
    hz: jnp.ndarray  #: n.h, clamped to >= COS_MIN
    hdot: jnp.ndarray  #: h.wo = h.wi, clamped to >= COS_MIN
    dot_io: jnp.ndarray  #: wi.wo
    valid: jnp.ndarray  #: both directions above the horizon


def local_frame(ix, iy, iz, ox, oy, oz) -> Local:
    """Build :class:`Local` from the six direction components (broadcasting)."""
    ix, iy, iz, ox, oy, oz = jnp.broadcast_arrays(ix, iy, iz, ox, oy, oz)
    valid = (iz > 0) & (oz > 0)
    ix, iy, ox, oy = (jnp.where(valid, a, 0.0) for a in (ix, iy, ox, oy))
    iz, oz = (jnp.where(valid, a, 1.0) for a in (iz, oz))
    sx, sy, sz = ix + ox, iy + oy, iz + oz
    # |wi + wo| >= iz + oz > 0 on valid lanes, and 2 on substituted ones.
    norm = safe_sqrt(sx * sx + sy * sy + sz * sz)
    hx, hy, hz = sx / norm, sy / norm, sz / norm
    dot_io = ix * ox + iy * oy + iz * oz
    hdot = 0.5 * norm  # h.wo = |wi + wo| / 2 for unit vectors
    return Local(
        ix, iy, iz, ox, oy, oz,
        ci=jnp.maximum(iz, COS_MIN),
        co=jnp.maximum(oz, COS_MIN),
        hx=hx, hy=hy, hz=jnp.maximum(hz, COS_MIN),
        hdot=jnp.maximum(hdot, COS_MIN),
        dot_io=dot_io,
        valid=valid,
    )

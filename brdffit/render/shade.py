"""The lighting pass: each pixel of a G-buffer shaded with the model's own ``eval_soa``.

Radiance convention (linear, in the units of the lights)::

    L_o = sum over lights of f(wi, wo) E_l max(0, n.wi)  +  ambient * rho_d

``f`` is the model's BRDF (1/sr, no cosine), evaluated by ``model.eval_soa``
on directions in the pixel's local frame (normal z, tangent x, bitangent y),
the very function the fitter uses, so a preview cannot disagree with a fit.
``E_l`` is the light's irradiance at normal incidence (``intensity * colour``
for a directional light, ``intensity * colour / r^2`` for a point light).
The ambient term is a uniform environment of radiance ``ambient`` seen by
the diffuse lobe only: ``rho_d`` is the sum of the model's diffuse colour
parameters (kd, albedo or rd; times the albedo map), so a Lambert surface
under ambient ``a`` alone has radiance ``a * albedo``.

Isotropic models read no tangents: their value does not depend on the
frame's rotation about the normal, and the frame is built from the normal
here (Duff et al. 2017, 'Building an orthonormal basis, revisited', JCGT 6(1)).

Lights that cannot reach any covered pixel (``n.wi <= 0`` everywhere, tested
in O(1) per light against a bound kept with the G-buffer) and lights of zero
power are culled before the pass; the rest are packed into a fixed-capacity
array and looped over with a traced trip count, so the compiled kernel is the
same whatever the lights do.  One light per pass over the pixels: fusing four
lights into one pass was measured 5-10% faster for Cook-Torrance but 1.7x
slower for the conductor models, and it compiles about 1 s longer.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Mapping, Sequence

import numpy as np

from .. import aot
import jax
import jax.numpy as jnp
from ..errors import BrdfError
from ..models import Model, as_param_arrays, get_model, is_builtin
from ._compile import counted
from .gbuffer import GBuffer, slots
from .image import encode_srgb, tonemap, write_exr, write_png
from .raster import TILE, tile_grid
from .scene import DirectionalLight, Light, PointLight, check_range, default_lights

#: colour channels of every rendered image
CHANNELS = 3


# --- inputs at the edge -----------------------------------------------------------
def prepare_params(model: Model, params: Mapping | None, dtype=np.float32) -> dict[str, np.ndarray]:
    """Validate parameters (names, bounds) and give colour parameters 3 channels.

    Missing parameters take the model's defaults.  A colour parameter may hold
    1 value (grey) or 3 (RGB); other channel counts are an error.
    """
    params = dict(params or {})
    checked = as_param_arrays(model, params)
    out = {}
    for s in model.params:
        v = np.asarray(checked.get(s.name, s.default), np.float64)
        if s.per_channel:
            v = np.atleast_1d(v)
            if v.shape[0] not in (1, CHANNELS):
                raise BrdfError(f"parameter '{s.name}' has {v.shape[0]} channels; "
                                f"the renderer draws 1 (grey) or 3 (RGB)")
            v = np.broadcast_to(v, (CHANNELS,))
        out[s.name] = np.asarray(v, dtype)
    return out


def check_colour(value, what: str) -> np.ndarray:
    v = np.atleast_1d(np.asarray(value, np.float64))
    if v.shape not in ((1,), (3,)) or not np.all(np.isfinite(v)) or np.any(v < 0):
        raise BrdfError(f"{what}: expected one or three finite numbers >= 0, got {value!r}")
    check_range(v, what)
    return np.broadcast_to(v, (3,)).copy()


def pack_lights(lights: Sequence[Light], bound: np.ndarray | None = None, cull: bool = True, dtype=np.float32):
    """Lights as (position/direction with w, rgb irradiance) arrays of a bucketed capacity.

    Returns (lpos [cap, 4], lrgb [cap, 3], n_active).  Culled lights are left out;
    the active ones come first.
    """
    rows = []
    for light in lights:
        if isinstance(light, PointLight):
            x = np.array([*light.position, 1.0])
        elif isinstance(light, DirectionalLight):
            x = np.array([*light.direction, 0.0])
        else:
            raise BrdfError(f"not a light: {light!r}")
        rgb = np.asarray(light.colour) * light.intensity
        if cull and (not np.any(rgb > 0) or (bound is not None and not _can_reach(bound, x))):
            continue
        rows.append((x, rgb))
    cap = max(4, 1 << max(0, len(lights) - 1).bit_length())
    lpos = np.tile(np.array([0.0, 0.0, 1.0, 0.0], dtype), (cap, 1))  # padding: a harmless direction, rgb 0
    lrgb = np.zeros((cap, 3), dtype)
    for k, (x, rgb) in enumerate(rows):
        lpos[k], lrgb[k] = x, rgb
    return lpos, lrgb, len(rows)


def _can_reach(bound: np.ndarray, x: np.ndarray) -> bool:
    """Whether some covered pixel may have n.wi > 0 (see ``raster._bound``)."""
    lo, hi = bound[:4], bound[4:]
    if not np.all(np.isfinite(bound)) or np.any(lo > hi):
        return False  # nothing covered
    return float(np.sum(np.maximum(lo * x, hi * x))) > 0.0


# --- the kernel ----------------------------------------------------------------------
def onb(nx, ny, nz):
    """A tangent and bitangent for unit normals (Duff et al. 2017, listing 3), branchless."""
    s = jnp.where(nz >= 0, 1.0, -1.0)
    a = -1.0 / (s + nz)
    b = nx * ny * a
    return (1.0 + s * nx * nx * a, s * b, -s * nx), (b, s + ny * ny * a, -ny)


_STATIC_MODELS: dict[str, Model] = {}


def _static_model(model: Model) -> Model:
    """One Model object per registered name or sum, so that rebuilt sums reuse a compiled kernel."""
    try:
        ref = get_model(model.name)
    except BrdfError:
        return model
    if ref.params != model.params:
        return model
    if ref.fn is model.fn:
        return ref
    if "+" in model.name:
        return _STATIC_MODELS.setdefault(model.name, model)
    return model


def _plane(v):
    """Drop the length-1 channel axis of a mapped (per-pixel) value."""
    return v[..., 0] if jnp.ndim(v) == 3 else v


def _eval(model: Model, p, ix, iy, iz, ox, oy, oz):
    return _plane(model.eval_soa(p, ix, iy, iz, ox, oy, oz))


def _shade_pixels(planes, params, lpos, lrgb, n_active, eye, ambient, background, model: Model):
    """Radiance planes over the G-buffer's [T, 64] planes."""
    mask = planes["mask"]
    n = (planes["nx"], planes["ny"], planes["nz"])
    p = (planes["px"], planes["py"], planes["pz"])
    sl = slots(model)
    # per-channel parameter dicts; mapped ones become per-pixel ([H, W, 1] keeps eval_soa's channel axis)
    chan = []
    for c in range(CHANNELS):
        pc = {}
        for s in model.params:
            v = params[s.name][c] if s.per_channel else params[s.name]
            if s.name in sl.diffuse and "cr" in planes:
                v = (v * planes[("cr", "cg", "cb")[c]])[..., None]
            elif s.name in sl.specular and "sr" in planes:
                v = (v * planes[("sr", "sg", "sb")[c]])[..., None]
            elif s.name in sl.roughness and "rough" in planes:
                v = v * planes["rough"]
            pc[s.name] = v
        chan.append(pc)

    def frame():
        if "tx" in planes:
            return (planes["tx"], planes["ty"], planes["tz"]), (planes["bx"], planes["by"], planes["bz"])
        return onb(*n)

    def local(w):
        t, b = frame()
        return (t[0] * w[0] + t[1] * w[1] + t[2] * w[2], b[0] * w[0] + b[1] * w[1] + b[2] * w[2],
                n[0] * w[0] + n[1] * w[1] + n[2] * w[2])

    def view():
        wo = [eye[k] - p[k] for k in range(3)]
        inv = jax.lax.rsqrt(wo[0] * wo[0] + wo[1] * wo[1] + wo[2] * wo[2])
        return local([c * inv for c in wo])

    def one(l, acc):
        x = lpos[l]
        d = [x[k] - x[3] * p[k] for k in range(3)]  # w = 1: toward a point; w = 0: a direction
        r2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
        inv = jax.lax.rsqrt(r2)
        ix, iy, iz = local([c * inv for c in d])
        ox, oy, oz = view()  # recomputed per light: cheaper than three more planes to read
        weight = jnp.maximum(iz, 0.0) * jnp.where(x[3] > 0, 1.0 / r2, 1.0)
        return tuple(acc[c] + _eval(model, chan[c], ix, iy, iz, ox, oy, oz) * (weight * lrgb[l, c])
                     for c in range(CHANNELS))

    zero = jnp.zeros_like(n[0])
    acc = jax.lax.fori_loop(0, n_active, one, (zero,) * CHANNELS)
    out = []
    for c in range(CHANNELS):
        rho = sum(_plane(chan[c][k]) for k in sl.diffuse) if sl.diffuse else 0.0
        out.append(jnp.where(mask, acc[c] + ambient[c] * rho, background[c]))
    return tuple(out)


@aot.jit("render/lighting", static_argnames=("model", "size"), enabled=lambda s: is_builtin(s["model"]))
@counted("lighting")
def _shade(planes, params, lpos, lrgb, n_active, eye, ambient, background, tiles, *, model: Model, size):
    """Shade the G-buffer's tiles, then lay them out as [H, W] planes on the background."""
    out = _shade_pixels(planes, params, lpos, lrgb, n_active, eye, ambient, background, model)
    w, h = size
    ntx, nty, n_tiles = tile_grid(size)
    full = []
    for c in range(CHANNELS):
        dst = jnp.full((n_tiles + 1, TILE * TILE), background[c], out[c].dtype)  # row n_tiles: padding
        dst = dst.at[tiles].set(out[c], mode="promise_in_bounds")[:n_tiles]
        full.append(dst.reshape(nty, ntx, TILE, TILE).transpose(0, 2, 1, 3).reshape(nty * TILE, ntx * TILE)[:h, :w])
    return tuple(full)


@dataclasses.dataclass(frozen=True, eq=False)
class Frame:
    """A rendered image: linear radiance planes (R, G, B) of ``[H, W]`` float32, and its G-buffer."""

    planes: tuple[jax.Array, jax.Array, jax.Array] = dataclasses.field(repr=False)
    gbuffer: GBuffer = dataclasses.field(repr=False)
    lights_shaded: int = 0

    @functools.cached_property
    def rgb(self) -> np.ndarray:
        """``[H, W, 3]`` float32 linear radiance."""
        return np.stack([np.asarray(p) for p in self.planes], axis=-1)

    def srgb8(self, exposure: float = 0.0, tone: str = "reinhard") -> np.ndarray:
        return tonemap(self.planes, exposure, tone)

    def save_png(self, path, exposure: float = 0.0, tone: str = "reinhard") -> None:
        write_png(path, self.srgb8(exposure, tone))

    def save_exr(self, path, half: bool = False) -> None:
        write_exr(path, self.planes, half=half)


def lighting_pass(gbuffer: GBuffer, model: Model | str, params: Mapping | None = None,
                  lights: Sequence[Light] | None = None, ambient=0.0, background=(0.0, 0.0, 0.0), *,
                  cull_lights: bool = True) -> Frame:
    """Shade ``gbuffer`` with ``model`` and ``params`` under ``lights`` plus ``ambient``.

    Only the lighting kernel runs: a parameter, model or light change on a
    cached G-buffer costs one pass.  ``lights`` defaults to
    :func:`~brdffit.render.scene.default_lights`.
    """
    model = _static_model(get_model(model))
    if model.anisotropic and "tx" not in gbuffer.planes:
        raise BrdfError(f"model '{model.name}' is anisotropic: the G-buffer needs tangents "
                        "(geometry_pass(..., needs=Needs(tangents=True)) or needs=model)")
    dtype = np.dtype(gbuffer.planes["nx"].dtype)
    p = prepare_params(model, params, dtype)
    lights = default_lights() if lights is None else tuple(lights)
    lpos, lrgb, n_active = pack_lights(lights, gbuffer.bound, cull_lights, dtype)
    planes = _shade(dict(gbuffer.planes), {k: jnp.asarray(v) for k, v in p.items()}, jnp.asarray(lpos),
                    jnp.asarray(lrgb), jnp.asarray(n_active, jnp.int32),
                    jnp.asarray(gbuffer.camera.eye, dtype), jnp.asarray(check_colour(ambient, "ambient"), dtype),
                    jnp.asarray(check_colour(background, "background"), dtype), jnp.asarray(gbuffer.tiles),
                    model=model, size=tuple(gbuffer.size))
    return Frame(planes, gbuffer, n_active)


def gbuffer_images(gbuffer, model=None, params=None) -> dict[str, np.ndarray]:
    """Each G-buffer target as a displayable uint8 image, like the thesis's G-buffer figure.

    Directions map [-1, 1] to [0, 255]; positions are scaled to the covered box;
    colour, specular and roughness show the material values the lighting pass
    reads (the map times the model's parameter, where ``model`` is given).
    """
    mask = gbuffer.mask
    sl = slots(model) if model is not None else None
    p = prepare_params(model, params) if model is not None else {}
    out = {}
    for name in gbuffer.targets:
        a = np.asarray(gbuffer.target(name), np.float64)
        if name in ("normal", "tangent", "bitangent"):
            y = 0.5 * a + 0.5
        elif name == "position":
            lo = a[mask].min(axis=0) if mask.any() else np.zeros(3)
            hi = a[mask].max(axis=0) if mask.any() else np.ones(3)
            y = (a - lo) / np.where(hi > lo, hi - lo, 1.0)
        else:
            names = {"colour": sl.diffuse, "specular": sl.specular, "roughness": sl.roughness}[name] if sl else ()
            scale = sum((p[n] for n in names), np.zeros(3) if name != "roughness" else 0.0) if names else 1.0
            y = a * scale
            y = np.asarray(encode_srgb(jnp.clip(y, 0, 1))) if name != "roughness" else y
        y = np.where(mask[..., None] if y.ndim == 3 else mask, np.clip(y, 0.0, 1.0), 0.0)
        out[name] = np.round(y * 255).astype(np.uint8)
    out["mask"] = (mask * 255).astype(np.uint8)
    return out

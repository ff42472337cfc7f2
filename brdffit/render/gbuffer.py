"""The geometry pass and its G-buffer: the targets a scene's material reads, and nothing else.

The thesis's engine writes seven targets: colour, normal, specular, position,
roughness, tangent and bitangent.  Here normal and position are always
written (the lighting pass needs both for every light), and the others only
where the material reads them (:class:`Needs`):

======================  ==============================================================
target                  written when
======================  ==============================================================
tangent, bitangent      the model is anisotropic (6 planes of 13; measured here 1.05-1.2x
                        the geometry pass; isotropic models get a frame built from the
                        normal in the lighting pass, and their value does not depend on it)
colour                  an object has an albedo map (values multiply the diffuse colour)
specular                an object has a specular map (multiplies the specular colour)
roughness               an object has a roughness map and the model a roughness
======================  ==============================================================

UVs are computed only for textured objects, and consumed here.  Every target
is a struct of planes (``nx, ny, nz`` and so on) plus a coverage ``mask``,
each ``[T, 64]``: only the T tiles of 8x8 pixels that the scene may cover
are held (see :mod:`brdffit.render.raster`); uncovered pixels hold zeros.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Mapping

import numpy as np

from .. import aot
import jax
import jax.numpy as jnp
from ..errors import BrdfError
from ..models import Model, get_model
from . import raster
from ._compile import counted
from .scene import Camera, Mesh, Scene, as_scene

#: target name -> its planes, in the thesis's order
TARGETS: dict[str, tuple[str, ...]] = {
    "colour": ("cr", "cg", "cb"),
    "normal": ("nx", "ny", "nz"),
    "specular": ("sr", "sg", "sb"),
    "position": ("px", "py", "pz"),
    "roughness": ("rough",),
    "tangent": ("tx", "ty", "tz"),
    "bitangent": ("bx", "by", "bz"),
}

@dataclasses.dataclass(frozen=True)
class Slots:
    """Which parameters of a model the texture targets scale (names, possibly ``lobe.name``)."""

    diffuse: tuple[str, ...]
    specular: tuple[str, ...]
    roughness: tuple[str, ...]


@functools.lru_cache(maxsize=None)
def _slots_by_params(params) -> Slots:
    return Slots(
        diffuse=tuple(s.name for s in params if s.per_channel and s.role == "diffuse"),
        specular=tuple(s.name for s in params if s.per_channel and s.role == "specular"),
        roughness=tuple(s.name for s in params if not s.per_channel and s.role == "roughness"),
    )


def slots(model: Model) -> Slots:
    """The parameters the texture targets scale, by their declared role: diffuse colour (kd, albedo,
    rd), specular colour (ks, f0, rs) and roughness (roughness, alpha, alpha_x, alpha_y, sigma).

    Lobe exponents (Phong's exponent, Ashikhmin-Shirley's nu, nv) have the role
    ``exponent``, not ``roughness``: a roughness map leaves those models unchanged.
    """
    return _slots_by_params(model.params)


@dataclasses.dataclass(frozen=True)
class Needs:
    """The optional G-buffer targets to write (normal, position and mask always are)."""

    tangents: bool = False
    colour: bool = False
    specular: bool = False
    roughness: bool = False

    @classmethod
    def of(cls, model: Model | str, scene: Scene | None = None) -> "Needs":
        """The targets that ``model`` on ``scene`` reads: no more."""
        model = get_model(model)
        sl = slots(model)
        objs = as_scene(scene).objects if scene is not None else ()
        return cls(
            tangents=model.anisotropic,
            colour=bool(sl.diffuse) and any(o.albedo_map is not None for o in objs),
            specular=bool(sl.specular) and any(o.specular_map is not None for o in objs),
            roughness=bool(sl.roughness) and any(o.roughness_map is not None for o in objs),
        )

    @classmethod
    def all(cls) -> "Needs":
        """All seven targets of the thesis (unmapped objects get colour, specular, roughness 1)."""
        return cls(True, True, True, True)

    def __or__(self, other: "Needs") -> "Needs":
        return Needs(*(a or b for a, b in zip(dataclasses.astuple(self), dataclasses.astuple(other))))

    def covers(self, other: "Needs") -> bool:
        return (self | other) == self

    @property
    def targets(self) -> tuple[str, ...]:
        on = {"colour": self.colour, "normal": True, "specular": self.specular, "position": True,
              "roughness": self.roughness, "tangent": self.tangents, "bitangent": self.tangents}
        return tuple(t for t in TARGETS if on[t])


@dataclasses.dataclass(frozen=True, eq=False)
class GBuffer:
    """The geometry pass's output, cached by :class:`~brdffit.render.Renderer` between frames.

    planes : name -> ``[T, 64]`` array over the tiles listed in ``tiles``
        (``mask`` and the planes of each target in ``targets``); use :meth:`image`
        or :meth:`target` for ``[H, W]`` images
    tiles : the 8x8 tiles held, row-major ids, sorted; padded with the dummy id ``n_tiles``
    size : (width, height)
    bound : box of (n, -n.p) over covered pixels, for the lighting pass's light culling
    capacities : the rasterizer's work-item capacity per object (0 for analytic shapes);
        pass them back to :func:`geometry_pass`, with ``len(tiles)``, so that the next
        frame reuses the compiled kernels
    """

    planes: Mapping[str, jax.Array] = dataclasses.field(repr=False)
    tiles: np.ndarray = dataclasses.field(repr=False)
    size: tuple[int, int]
    camera: Camera
    needs: Needs
    bound: np.ndarray = dataclasses.field(repr=False)
    capacities: tuple[int, ...] = ()

    @property
    def targets(self) -> tuple[str, ...]:
        return tuple(t for t, ps in TARGETS.items() if all(p in self.planes for p in ps))

    @property
    def n_tiles(self) -> int:
        return raster.tile_grid(self.size)[2]

    @property
    def tiles_used(self) -> int:
        return int(np.sum(self.tiles < self.n_tiles))

    def image(self, plane, fill=0) -> np.ndarray:
        """A ``[T, 64]`` plane (this G-buffer's layout) as an ``[H, W]`` numpy image."""
        w, h = self.size
        ntx, nty, n_tiles = raster.tile_grid(self.size)
        a = np.asarray(plane)
        full = np.full((n_tiles + 1, raster.TILE * raster.TILE), fill, a.dtype)
        full[self.tiles] = a
        t = raster.TILE
        return full[:n_tiles].reshape(nty, ntx, t, t).transpose(0, 2, 1, 3).reshape(nty * t, ntx * t)[:h, :w]

    @functools.cached_property
    def mask(self) -> np.ndarray:
        """Coverage, ``[H, W]`` bool."""
        return self.image(self.planes["mask"], False)

    @property
    def coverage(self) -> float:
        return float(np.mean(self.mask))

    @property
    def nbytes(self) -> int:
        return sum(int(a.nbytes) for a in self.planes.values())

    def target(self, name: str) -> np.ndarray:
        """One target as an ``[H, W, 3]`` image (``[H, W]`` for roughness), numpy."""
        if name not in TARGETS:
            raise BrdfError(f"unknown G-buffer target '{name}' (targets: {', '.join(TARGETS)})")
        if name not in self.targets:
            raise BrdfError(f"the G-buffer has no '{name}' target (it holds: {', '.join(self.targets)})")
        ps = [self.image(self.planes[p]) for p in TARGETS[name]]
        return ps[0] if len(ps) == 1 else np.stack(ps, axis=-1)

    def pixel(self, row: int, col: int) -> dict[str, np.ndarray]:
        """The G-buffer entries of one pixel: target -> value (float64)."""
        return {t: np.asarray(self.target(t)[row, col], np.float64) for t in self.targets}


def check_size(size) -> tuple[int, int]:
    """Validate (width, height): positive integers, at most 16384 each."""
    try:
        w, h = (int(s) for s in size)
        ok = all(float(s) == int(s) for s in size)
    except (TypeError, ValueError):
        raise BrdfError(f"size {size!r}: expected (width, height)") from None
    if not ok or not (0 < w <= 16384 and 0 < h <= 16384):
        raise BrdfError(f"size {w}x{h}: width and height must be integers in [1, 16384]")
    return w, h


def _texture_array(tex, dtype):
    cache = tex.__dict__.setdefault("_device", {})
    key = np.dtype(dtype).name
    if key not in cache:
        cache[key] = jnp.asarray(np.ascontiguousarray(np.moveaxis(tex.data, 2, 0)), dtype)
    return cache[key]


def _sample(tex, u, v):
    """Bilinear, wrap-around lookup of a [C, h, w] texture at (u, v); C planes."""
    c, th, tw = tex.shape
    x = u * tw - 0.5
    y = (1.0 - v) * th - 0.5
    x0, y0 = jnp.floor(x), jnp.floor(y)
    fx, fy = x - x0, y - y0
    xi0 = jnp.mod(x0, tw).astype(jnp.int32)
    yi0 = jnp.mod(y0, th).astype(jnp.int32)
    xi1 = jnp.where(xi0 + 1 == tw, 0, xi0 + 1)
    yi1 = jnp.where(yi0 + 1 == th, 0, yi0 + 1)
    flat = tex.reshape(c, th * tw)
    out = []
    for k in range(c):
        g = flat[k]
        top = (1.0 - fx) * g[yi0 * tw + xi0] + fx * g[yi0 * tw + xi1]
        bot = (1.0 - fx) * g[yi1 * tw + xi0] + fx * g[yi1 * tw + xi1]
        out.append((1.0 - fy) * top + fy * bot)
    return out


@aot.jit("render/gbuffer", static_argnames=("needs",))
@counted("gbuffer_assemble")
def _assemble(objs, texs, *, needs: Needs):
    """Texture lookups per object, then depth compositing of several objects."""
    per_obj = []
    for o, tx in zip(objs, texs):
        o = dict(o)
        mask = o["mask"]
        one = jnp.ones_like(o["nx"])
        u = jnp.where(mask, o.pop("u", 0.0 * one), 0.0)
        v = jnp.where(mask, o.pop("v", 0.0 * one), 0.0)
        for target, key in (("colour", "albedo"), ("specular", "specular"), ("roughness", "roughness")):
            if not getattr(needs, target):
                continue
            names = TARGETS[target]
            vals = _sample(tx[key], u, v) if key in tx else [one] * len(names)
            if len(vals) < len(names):
                vals = vals * len(names)
            for n, val in zip(names, vals):
                o[n] = jnp.where(mask, val, 0.0)
        per_obj.append(o)
    out = per_obj[0]
    for o in per_obj[1:]:
        nearer = o["mask"] & (o["t"] < out["t"])
        merged = {k: jnp.where(nearer, o[k], out[k]) for k in out if k not in ("bound", "mask")}
        merged["mask"] = out["mask"] | o["mask"]
        merged["bound"] = jnp.concatenate([jnp.minimum(out["bound"][:4], o["bound"][:4]),
                                           jnp.maximum(out["bound"][4:], o["bound"][4:])])
        out = merged
    return out


def _as_needs(needs, scene) -> Needs:
    if needs is None:
        return Needs()
    if isinstance(needs, Needs):
        return needs
    if isinstance(needs, str) and needs == "all":
        return Needs.all()
    return Needs.of(needs, scene)


def geometry_pass(scene, camera: Camera | None = None, size=(512, 512), needs=None, *,
                  dtype=np.float32, capacities: tuple[int, ...] | None = None, tile_capacity: int = 0,
                  all_tiles: bool = False) -> GBuffer:
    """Fill the G-buffer of ``scene`` seen by ``camera`` at ``size`` = (width, height).

    ``needs`` is a :class:`Needs`, a model (its :meth:`Needs.of`), ``"all"`` or
    None (normal and position only).  float32 is the renderer's precision
    (``dtype=np.float64`` exists for accuracy checks).  ``capacities`` and
    ``tile_capacity`` are lower bounds for the shapes (see :class:`GBuffer`);
    ``all_tiles`` holds every tile, covered or not (for the benchmark).
    """
    scene = as_scene(scene)
    camera = camera or Camera()
    size = check_size(size)
    needs = _as_needs(needs, scene)
    caps = tuple(capacities or ())
    # first which tiles each object may cover, then the kernels over their union
    work = []
    for k, obj in enumerate(scene.objects):
        m = obj.transform.matrix()
        maps = {"albedo": obj.albedo_map if needs.colour else None,
                "specular": obj.specular_map if needs.specular else None,
                "roughness": obj.roughness_map if needs.roughness else None}
        maps = {key: _texture_array(t, dtype) for key, t in maps.items() if t is not None}
        if isinstance(obj.shape, Mesh):
            bins = raster.MeshBins(obj.shape, camera, m, size, tangents=needs.tangents, uv=bool(maps),
                                   dtype=dtype, capacity=caps[k] if k < len(caps) else 0)
            work.append((obj, m, maps, bins, bins.tiles))
        else:
            work.append((obj, m, maps, None, raster.analytic_tiles(obj.shape, camera, m, size)))
    n_tiles = raster.tile_grid(size)[2]
    held = np.arange(n_tiles, dtype=np.int32) if all_tiles else functools.reduce(np.union1d, [w[4] for w in work])
    tiles = raster.pad_tiles(held, size, tile_capacity)
    objs, texs, used = [], [], []
    for obj, m, maps, bins, _ in work:
        if bins is not None:
            objs.append(bins.raster(tiles))
            used.append(bins.capacity)
        else:
            objs.append(raster.cast(obj.shape, camera, m, size, tiles, tangents=needs.tangents, uv=bool(maps),
                                    dtype=dtype))
            used.append(0)
        texs.append(maps)
    if len(objs) == 1 and not (needs.colour or needs.specular or needs.roughness):
        out = dict(objs[0])
    else:
        out = dict(_assemble(tuple(objs), tuple(texs), needs=needs))
    bound = np.asarray(out.pop("bound"), np.float64)
    out.pop("t")
    return GBuffer(out, tiles, size, camera, needs, bound, tuple(used))

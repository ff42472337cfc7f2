"""Geometry kernels: analytic ray casting of spheres and planes, and a tiled rasterizer for meshes.

Every kernel works on the covered 8x8 tiles only: a plane is a
``[tiles, 64]`` array (one row per tile, its pixels row-major), so empty
tiles cost nothing in the geometry pass nor in the lighting pass, and no
gather or scatter is needed between them.  Which tiles may be covered is
decided before the kernels run: for spheres by a cone test of each tile
against the bounding sphere, for planes by the screen box of the square,
for meshes by binning.  Planes are struct of arrays, one array per
component (measured 3-10x faster in XLA on CPU than ``[..., 3]`` arrays);
camera and object transform are traced arrays, so moves never recompile.
Output planes of one object::

    t                      ray distance to the hit (inf where missed), for depth compositing
    mask                   coverage
    nx ny nz, px py pz     normal and position (world)
    tx ty tz, bx by bz     tangent and bitangent (only when tangents are needed)
    u v                    texture coordinates (only for textured objects; consumed by the G-buffer)
    bound                  box of (n, -n.p) over covered pixels, for light culling

Mesh rasterization (the thesis renders meshes by rasterization, too):

1. triangle setup (JAX): vertices to screen space; triangles facing away,
   behind the near plane, outside the view or between pixel centres are culled;
   normalized edge functions and a screen-linear 1/depth plane per triangle;
2. binning (numpy): each surviving triangle goes to the tiles its bounding
   box overlaps; each tile's list is cut into work items of ``ITEM``
   triangles, so crowded tiles cost in proportion to their triangles;
3. one dense fixed-shape kernel (JAX): items x ITEM triangles x 64 pixels,
   depth test by a max over packed (1/depth, triangle) int64 keys, items
   merged per tile with a sorted segment max;
4. resolve (JAX): per pixel, the winning triangle's attributes, with
   perspective-correct barycentrics from a ray-triangle intersection
   (Moller and Trumbore 1997, 'Fast, minimum storage ray-triangle intersection').

The numbers of tiles and items vary with the view, so their capacities are
bucketed (four sizes per octave) and a caller may pass the previous
capacities back in: the shapes, and so the compiled kernels, stay the same
from frame to frame.
"""

from __future__ import annotations

import math

import numpy as np

from .. import aot
import jax
import jax.numpy as jnp
from ._compile import counted
from .scene import Camera, Mesh, Plane, Sphere

#: tile side in pixels
TILE = 8
#: triangles per work item of the tile kernel (measured on the 80k-triangle torus: 8 and 16 alike,
#: 32 1.8x slower: padding of half-empty items outweighs the fewer items to merge)
ITEM = 16
#: nearest depth a mesh vertex may have (triangles crossing it are culled, not clipped)
NEAR = 1e-4
#: inside-test tolerance on normalized barycentrics: closes pinholes on shared edges
EDGE_EPS = 1e-5


def camera_array(camera: Camera, size: tuple[int, int], dtype=np.float32) -> np.ndarray:
    """(4, 3): eye, forward, right * tan(fov/2) * aspect, up * tan(fov/2)."""
    w, h = size
    f, r, u = camera.basis()
    ty = math.tan(math.radians(camera.fov) / 2.0)
    return np.stack([np.asarray(camera.eye), f, r * ty * (w / h), u * ty]).astype(dtype)


def bucket(n: int, floor: int = 64) -> int:
    """Round up to one of four sizes per octave (at most 25% padding), at least ``floor``."""
    n = max(int(n), floor)
    step = 1 << max(0, n.bit_length() - 3)
    return -(-n // step) * step


def tile_grid(size) -> tuple[int, int, int]:
    """(tiles across, tiles down, tiles in all) for an image of size (width, height)."""
    w, h = size
    ntx, nty = -(-w // TILE), -(-h // TILE)
    return ntx, nty, ntx * nty


def pad_tiles(tiles: np.ndarray, size, capacity: int = 0, exact: bool = False) -> np.ndarray:
    """Sorted tile ids padded to a bucketed capacity (at least ``capacity``) with the dummy tile
    ``n_tiles`` (below the image); ``exact`` (for the benchmark) does not pad.
    """
    n_tiles = tile_grid(size)[2]
    cap = max(len(tiles), 1) if exact else bucket(max(len(tiles), capacity), floor=16)
    out = np.full(cap, n_tiles, np.int32)
    out[: len(tiles)] = tiles
    return out


def _pixels(tiles, size, dtype):
    """Pixel centres (x, y) of each tile's 64 pixels, [tiles, 64], and whether they lie in the image."""
    w, h = size
    ntx = tile_grid(size)[0]
    lane = jnp.arange(TILE * TILE, dtype=jnp.int32)
    xi = (tiles % ntx)[:, None] * TILE + lane[None, :] % TILE
    yi = (tiles // ntx)[:, None] * TILE + lane[None, :] // TILE
    inside = (xi < w) & (yi < h)
    return xi.astype(dtype) + 0.5, yi.astype(dtype) + 0.5, inside


def _rays(cam, x, y, size):
    """Unit primary-ray directions through pixel centres (x, y), three planes."""
    w, h = size
    sx = x * (2.0 / w) - 1.0
    sy = 1.0 - y * (2.0 / h)
    d = [cam[1, k] + sx * cam[2, k] + sy * cam[3, k] for k in range(3)]
    inv = jax.lax.rsqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    return d[0] * inv, d[1] * inv, d[2] * inv


def _unit(x, y, z):
    inv = jax.lax.rsqrt(jnp.maximum(x * x + y * y + z * z, jnp.finfo(x.dtype).tiny))
    return x * inv, y * inv, z * inv


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _tangent_frame(n, t):
    """Gram-Schmidt t against the unit normal n; bitangent = n x t."""
    d = _dot(n, t)
    t = _unit(*(t[k] - d * n[k] for k in range(3)))
    return t, _cross(n, t)


def _bound(mask, n, p):
    """Box of v = (n, -n.p) over covered pixels (8 numbers: lows, highs), for light culling.

    A light at homogeneous x = (l, w) can light some pixel only if max v.x > 0,
    and max v.x <= sum_k max(lo_k x_k, hi_k x_k): a conservative O(1) test per light.
    """
    v = (*n, -_dot(n, p))
    big = jnp.asarray(jnp.finfo(n[0].dtype).max, n[0].dtype)
    lo = [jnp.min(jnp.where(mask, c, big)) for c in v]
    hi = [jnp.max(jnp.where(mask, c, -big)) for c in v]
    return jnp.stack(lo + hi)


def _finish(out, mask, t, n, p, tb, uv, needs_tangents):
    out.update(mask=mask, t=jnp.where(mask, t, jnp.inf))
    zero = jnp.zeros_like(t)
    for name, comp in zip(("nx", "ny", "nz", "px", "py", "pz"), (*n, *p)):
        out[name] = jnp.where(mask, comp, zero)
    if needs_tangents:
        for name, comp in zip(("tx", "ty", "tz", "bx", "by", "bz"), (*tb[0], *tb[1])):
            out[name] = jnp.where(mask, comp, zero)
    if uv is not None:
        out["u"], out["v"] = uv
    out["bound"] = _bound(mask, n, p)
    return out


# --- analytic shapes -----------------------------------------------------------
@aot.jit("render/cast", static_argnames=("kind", "size", "tangents", "uv"))
@counted("cast")
def _cast(cam, m, minv, extent, tiles, *, kind, size, tangents, uv):
    x_pix, y_pix, in_image = _pixels(tiles, size, cam.dtype)
    d = _rays(cam, x_pix, y_pix, size)
    eye = cam[0]
    # the ray in object space: o' = M^-1 (eye - position), d' = M^-1 d (not unit: t stays the world distance)
    rel = [eye[k] - m[k, 3] for k in range(3)]
    o = [minv[r, 0] * rel[0] + minv[r, 1] * rel[1] + minv[r, 2] * rel[2] for r in range(3)]
    do = [minv[r, 0] * d[0] + minv[r, 1] * d[1] + minv[r, 2] * d[2] for r in range(3)]
    out = {}
    if kind == "sphere":
        r = extent
        a = _dot(do, do)
        b = _dot(o, do)
        s = b / a
        q = [o[k] - s * do[k] for k in range(3)]
        # discriminant without the cancellation of b^2 - a c (Haines et al. 2019, Ray Tracing Gems, ch. 7)
        disc = a * (r * r - _dot(q, q))
        hit = disc >= 0
        sq = jnp.sqrt(jnp.where(hit, disc, 0.0))
        t_near = (-b - sq) / a
        t = jnp.where(t_near > 0, t_near, (-b + sq) / a)
        hit = hit & (t > 0) & in_image
        x = [o[k] + t * do[k] for k in range(3)]  # object-space hit; the object normal is x / r
        n = _unit(*(minv[0, k] * x[0] + minv[1, k] * x[1] + minv[2, k] * x[2] for k in range(3)))
        tb = None
        if tangents:
            east = (x[2], jnp.zeros_like(x[0]), -x[0])  # y x n: along +u
            pole = (x[0] * x[0] + x[2] * x[2]) <= 1e-12 * r * r
            east = (jnp.where(pole, 1.0, east[0]), east[1], jnp.where(pole, 0.0, east[2]))
            tw = [m[k, 0] * east[0] + m[k, 1] * east[1] + m[k, 2] * east[2] for k in range(3)]
            tb = _tangent_frame(n, tw)
        coords = None
        if uv:
            xn = [c / r for c in x]
            coords = (jnp.arctan2(xn[0], xn[2]) * (0.5 / math.pi) + 0.5,
                      0.5 + jnp.arcsin(jnp.clip(xn[1], -1.0, 1.0)) * (1.0 / math.pi))
    else:  # plane y = 0, |x|, |z| <= size / 2
        half = 0.5 * extent
        ok = do[1] != 0
        t = -o[1] / jnp.where(ok, do[1], 1.0)
        xo, zo = o[0] + t * do[0], o[2] + t * do[2]
        hit = ok & (t > 0) & (jnp.abs(xo) <= half) & (jnp.abs(zo) <= half) & in_image
        n0 = _unit(minv[1, 0], minv[1, 1], minv[1, 2])
        facing = _dot(n0, d) > 0  # shade the side the camera sees
        n = tuple(jnp.where(facing, -c, c) for c in n0)
        tb = None
        if tangents:
            tb = _tangent_frame(n, tuple(jnp.broadcast_to(m[k, 0], t.shape) for k in range(3)))
        coords = (xo / extent + 0.5, 0.5 - zo / extent) if uv else None
    p = tuple(eye[k] + t * d[k] for k in range(3))
    return _finish(out, hit, t, n, p, tb, coords, tangents)


def _inverse(m: np.ndarray) -> np.ndarray:
    return np.linalg.inv(np.vstack([m, [0.0, 0.0, 0.0, 1.0]]))[:3, :3]


def analytic_tiles(shape: Sphere | Plane, camera: Camera, m: np.ndarray, size) -> np.ndarray:
    """Tiles a sphere or plane may cover (conservative), sorted.

    Sphere: a tile is kept where the cone about its centre ray that holds its
    corners meets the bounding sphere.  Plane: the screen box of the square's
    corners (every tile where a corner is behind the camera).
    """
    w, h = size
    ntx, nty, n_tiles = tile_grid(size)
    cam = camera_array(camera, size, np.float64)
    eye = cam[0]
    if isinstance(shape, Sphere):
        centre = m[:, 3]
        radius = shape.radius * np.linalg.norm(m[:, :3], ord=2)  # the largest stretch of the transform
        to_c = centre - eye
        dist = np.linalg.norm(to_c)
        if dist <= radius * (1.0 + 1e-9):
            return np.arange(n_tiles, dtype=np.int32)
        tx, ty = np.meshgrid(np.arange(ntx), np.arange(nty))
        x0, y0 = tx.ravel() * TILE, ty.ravel() * TILE
        xs = np.stack([x0, x0 + TILE, x0, x0 + TILE, x0 + TILE / 2]).astype(np.float64)
        ys = np.stack([y0, y0, y0 + TILE, y0 + TILE, y0 + TILE / 2]).astype(np.float64)
        d = (cam[1][None, None] + ((xs * (2.0 / w) - 1.0)[..., None] * cam[2])
             + ((1.0 - ys * (2.0 / h))[..., None] * cam[3]))
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        cos_half = np.min(np.sum(d[:4] * d[4][None], axis=-1), axis=0)  # cone half-angle about the centre ray
        half = np.arccos(np.clip(cos_half, -1.0, 1.0))
        ang = np.arccos(np.clip(d[4] @ (to_c / dist), -1.0, 1.0))
        keep = ang <= half + np.arcsin(radius / dist) + 1e-6
        return np.flatnonzero(keep).astype(np.int32)
    hs = 0.5 * shape.size
    corners = np.array([[a, 0.0, b, 1.0] for a in (-hs, hs) for b in (-hs, hs)]) @ np.vstack([m, [0, 0, 0, 1]]).T
    rel = corners[:, :3] - eye
    cz = rel @ cam[1]
    if np.any(cz <= 1e-6):
        return np.arange(n_tiles, dtype=np.int32)
    X = (rel @ cam[2] / (cz * (cam[2] @ cam[2])) + 1.0) * 0.5 * w
    Y = (1.0 - rel @ cam[3] / (cz * (cam[3] @ cam[3]))) * 0.5 * h
    tx0, tx1 = (int(np.clip(np.floor(v / TILE), 0, ntx - 1)) for v in (X.min() - 1, X.max() + 1))
    ty0, ty1 = (int(np.clip(np.floor(v / TILE), 0, nty - 1)) for v in (Y.min() - 1, Y.max() + 1))
    if X.max() < -1 or X.min() > w + 1 or Y.max() < -1 or Y.min() > h + 1:
        return np.zeros(0, np.int32)
    ty, tx = np.mgrid[ty0:ty1 + 1, tx0:tx1 + 1]
    return (ty * ntx + tx).ravel().astype(np.int32)


def cast(shape: Sphere | Plane, camera: Camera, m: np.ndarray, size, tiles: np.ndarray, *, tangents: bool,
         uv: bool, dtype=np.float32):
    """Ray cast one analytic shape placed by the 3x4 matrix ``m``, over the given (padded) tiles."""
    kind = "sphere" if isinstance(shape, Sphere) else "plane"
    extent = shape.radius if kind == "sphere" else shape.size
    return _cast(jnp.asarray(camera_array(camera, size, dtype)), jnp.asarray(m, dtype),
                 jnp.asarray(_inverse(m), dtype), jnp.asarray(extent, dtype), jnp.asarray(tiles),
                 kind=kind, size=tuple(size), tangents=tangents, uv=uv)


# --- meshes ----------------------------------------------------------------------
class MeshArrays:
    """A mesh's arrays on the device, SoA, padded to bucketed sizes.

    Vertices and faces are padded to one of four sizes per octave, so that
    meshes of similar size share compiled kernels; padding faces are
    degenerate (culled).  The last face column is the dummy triangle that
    empty table slots and uncovered pixels point at, so every gather is in bounds.
    """

    def __init__(self, mesh: Mesh, dtype, tangents: bool, uv: bool):
        v, f = mesh.vertices, mesh.faces
        nv = bucket(len(v) + 1)
        nf = bucket(len(f))

        def soa(a, fill=0.0):
            a = np.concatenate([a, np.full((nv - len(a), a.shape[1]), fill, a.dtype)], axis=0)
            return jnp.asarray(np.ascontiguousarray(a.T), dtype)

        self.n_faces = nf
        self.v = soa(v)
        self.n = soa(mesh.normals)
        faces = np.full((nf + 1, 3), len(v), np.int32)
        faces[: len(f)] = f
        self.f = jnp.asarray(np.ascontiguousarray(faces.T))
        self.t = soa(mesh.vertex_tangents) if tangents else None
        self.uv = soa(mesh.uvs) if uv else None


def mesh_arrays(mesh: Mesh, dtype, tangents: bool, uv: bool) -> MeshArrays:
    key = (np.dtype(dtype).name, tangents, uv)
    cache = mesh._cache.setdefault("device", {})
    if key not in cache:
        cache[key] = MeshArrays(mesh, dtype, tangents, uv)
    return cache[key]


@aot.jit("render/mesh_setup", static_argnames=("size", "cull"))
@counted("mesh_setup")
def _setup(v, f, cam, m, *, size, cull=True):
    """Per-vertex world and screen positions; per-triangle edge planes, cull flags, tile boxes.

    ``cull=False`` (for the benchmark) keeps triangles that face away, lie outside the view or
    between pixel centres: they are binned to the tiles nearest their box and tested.
    """
    w, h = size
    eye = cam[0]
    pw = [m[k, 0] * v[0] + m[k, 1] * v[1] + m[k, 2] * v[2] + m[k, 3] for k in range(3)]
    rel = [pw[k] - eye[k] for k in range(3)]
    tx = jnp.sum(cam[2] * cam[2])
    ty = jnp.sum(cam[3] * cam[3])
    cz = _dot(rel, [cam[1, k] for k in range(3)])
    safe = jnp.where(cz > NEAR, cz, 1.0)
    sx = _dot(rel, [cam[2, k] for k in range(3)]) / (safe * tx)
    sy = _dot(rel, [cam[3, k] for k in range(3)]) / (safe * ty)
    X = (sx + 1.0) * (0.5 * w)
    Y = (1.0 - sy) * (0.5 * h)
    iw = 1.0 / safe
    i0, i1, i2 = f[0, :-1], f[1, :-1], f[2, :-1]
    X0, X1, X2 = X[i0], X[i1], X[i2]
    Y0, Y1, Y2 = Y[i0], Y[i1], Y[i2]
    z0, z1, z2 = iw[i0], iw[i1], iw[i2]
    area = (X1 - X0) * (Y2 - Y0) - (X2 - X0) * (Y1 - Y0)
    ok_area = area != 0
    inv = 1.0 / jnp.where(ok_area, area, 1.0)
    # lambda0 = 1 + a0 (x - X0) + b0 (y - Y0), lambda1 = a1 (x - X0) + b1 (y - Y0): relative to
    # vertex 0, so that float32 keeps its digits for small triangles far from the origin
    a0, b0 = (Y1 - Y2) * inv, (X2 - X1) * inv
    a1, b1 = (Y2 - Y0) * inv, (X0 - X2) * inv
    za = a0 * (z0 - z2) + a1 * (z1 - z2)
    zb = b0 * (z0 - z2) + b1 * (z1 - z2)
    # at vertex 0: z = z0; the plane z0 + za (x - X0) + zb (y - Y0) (1/depth is linear in screen space)
    p0 = [c[i0] for c in pw]
    e1 = [pw[k][i1] - p0[k] for k in range(3)]
    e2 = [pw[k][i2] - p0[k] for k in range(3)]
    front = _dot(_cross(e1, e2), [eye[k] - p0[k] for k in range(3)]) > 0
    near = (cz[i0] > NEAR) & (cz[i1] > NEAR) & (cz[i2] > NEAR)
    # pixels whose centre (x + 0.5) the bounding box contains
    x0 = jnp.ceil(jnp.minimum(jnp.minimum(X0, X1), X2) - 0.5)
    x1 = jnp.floor(jnp.maximum(jnp.maximum(X0, X1), X2) - 0.5)
    y0 = jnp.ceil(jnp.minimum(jnp.minimum(Y0, Y1), Y2) - 0.5)
    y1 = jnp.floor(jnp.maximum(jnp.maximum(Y0, Y1), Y2) - 0.5)
    if cull:
        x0, y0 = jnp.maximum(x0, 0.0), jnp.maximum(y0, 0.0)
        x1, y1 = jnp.minimum(x1, w - 1.0), jnp.minimum(y1, h - 1.0)
        visible = front & near & ok_area & (x0 <= x1) & (y0 <= y1)
    else:
        x0, x1 = jnp.clip(jnp.minimum(x0, x1), 0.0, w - 1.0), jnp.clip(jnp.maximum(x0, x1), 0.0, w - 1.0)
        y0, y1 = jnp.clip(jnp.minimum(y0, y1), 0.0, h - 1.0), jnp.clip(jnp.maximum(y0, y1), 0.0, h - 1.0)
        visible = near & ok_area
    box = jnp.stack([x0, x1, y0, y1]).astype(jnp.int32) // TILE

    def pad(a, fill):
        return jnp.concatenate([a, jnp.full((1,), fill, a.dtype)])

    # the dummy triangle F never passes the inside test: lambda0 = 1 + (x - 1e9) < 0 on screen
    coef = jnp.stack([pad(X0, 1e9), pad(Y0, 0.0), pad(a0, 1.0), pad(b0, 0.0), pad(a1, 0.0), pad(b1, 0.0),
                      pad(z0, 0.0), pad(za, 0.0), pad(zb, 0.0)])
    return visible, box, coef, jnp.stack(pw)


def bin_triangles(visible: np.ndarray, box: np.ndarray, n_faces: int, size, capacity: int = 0, *,
                  exact: bool = False):
    """Tile lists as fixed-shape work items.

    Returns (table [items, ITEM] of triangles, tile id of each item, items needed,
    tiles with triangles): empty slots point at the dummy triangle ``n_faces``,
    padding items at the dummy tile ``n_tiles``.  The item count is bucketed
    and at least ``capacity``; ``exact`` (for the benchmark) sizes the table to
    the items needed, so that shapes follow the view.
    """
    ntx, nty, n_tiles = tile_grid(size)
    tri = np.flatnonzero(visible)
    tx0, tx1, ty0, ty1 = (box[k][tri] for k in range(4))
    nx = tx1 - tx0 + 1
    count = nx * (ty1 - ty0 + 1)
    total = int(count.sum())
    if total:
        start = np.cumsum(count) - count
        local = np.arange(total) - np.repeat(start, count)
        nxr = np.repeat(nx, count)
        tile = (np.repeat(ty0, count) + local // nxr) * ntx + np.repeat(tx0, count) + local % nxr
        pair_tri = np.repeat(tri, count)
        # a counting sort by tile: stable radix sort when tile ids fit in int16
        order = np.argsort(tile.astype(np.int16 if n_tiles < 32768 else np.int32), kind="stable")
        tile, pair_tri = tile[order], pair_tri[order]
    else:
        tile = np.zeros(0, np.int64)
        pair_tri = np.zeros(0, np.int64)
    per_tile = np.bincount(tile, minlength=n_tiles)
    items = -(-per_tile // ITEM)
    needed = int(items.sum())
    cap = max(needed, 1) if exact else bucket(max(needed, capacity))
    item_start = np.cumsum(items) - items
    tile_start = np.cumsum(per_tile) - per_tile
    rank = np.arange(len(tile)) - tile_start[tile]
    table = np.full((cap, ITEM), n_faces, np.int32)
    table[item_start[tile] + rank // ITEM, rank % ITEM] = pair_tri
    item_tile = np.full(cap, n_tiles, np.int32)
    item_tile[:needed] = np.repeat(np.arange(n_tiles, dtype=np.int32), items)
    return table, item_tile, needed, np.flatnonzero(per_tile).astype(np.int32)


@aot.jit("render/mesh_raster", static_argnames=("size", "tangents", "uv"))
@counted("mesh_raster")
def _raster(table, item_seg, coef, pw, f, nrm, tan, uvs, cam, m, minv, tiles, *, size, tangents, uv):
    """Depth test and resolve over ``tiles``; ``item_seg`` is each item's row in ``tiles``."""
    dtype = cam.dtype
    n_faces = f.shape[1] - 1
    ntx = tile_grid(size)[0]
    n_rows = tiles.shape[0]
    # --- depth test: items x ITEM triangles x 64 pixels ---
    item_tile = tiles.at[item_seg].get(mode="fill", fill_value=tile_grid(size)[2])
    lane = jnp.arange(TILE * TILE)
    px = ((item_tile % ntx)[:, None] * TILE + lane[None, :] % TILE).astype(jnp.float32)[:, None, :] + 0.5
    py = ((item_tile // ntx)[:, None] * TILE + lane[None, :] // TILE).astype(jnp.float32)[:, None, :] + 0.5
    c = coef.astype(jnp.float32)[:, table][..., None]  # [9, items, ITEM, 1]
    dx, dy = px - c[0], py - c[1]
    l0 = 1.0 + c[2] * dx + c[3] * dy
    l1 = c[4] * dx + c[5] * dy
    inside = (l0 >= -EDGE_EPS) & (l1 >= -EDGE_EPS) & (l0 + l1 <= 1.0 + EDGE_EPS)
    z = c[6] + c[7] * dx + c[8] * dy  # 1/depth: larger is nearer
    bits = jax.lax.bitcast_convert_type(jnp.maximum(z, 0.0), jnp.int32).astype(jnp.int64)
    key = jnp.where(inside, (bits << 32) | table[..., None].astype(jnp.int64), 0)
    key = jax.ops.segment_max(jnp.max(key, axis=1), item_seg, num_segments=n_rows + 1,
                              indices_are_sorted=True)[:n_rows]
    x_pix, y_pix, in_image = _pixels(tiles, size, dtype)
    covered = (key > 0) & in_image
    tri = jnp.where(covered, (key & 0xFFFFFFFF).astype(jnp.int32), n_faces)
    # --- resolve: the winning triangle's attributes at each pixel ---
    d = _rays(cam, x_pix, y_pix, size)
    eye = cam[0]
    vi = [f[k][tri] for k in range(3)]
    P = [[pw[k][vi[j]] for k in range(3)] for j in range(3)]
    e1 = [P[1][k] - P[0][k] for k in range(3)]
    e2 = [P[2][k] - P[0][k] for k in range(3)]
    pvec = _cross(d, e2)
    det = _dot(e1, pvec)
    inv = 1.0 / jnp.where(covered & (det != 0), det, 1.0)
    tvec = [eye[k] - P[0][k] for k in range(3)]
    bu = _dot(tvec, pvec) * inv
    qvec = _cross(tvec, e1)
    bv = _dot(d, qvec) * inv
    t = _dot(e2, qvec) * inv
    b0 = 1.0 - bu - bv

    def interp(a, k):
        return b0 * a[k][vi[0]] + bu * a[k][vi[1]] + bv * a[k][vi[2]]

    # normals transform with the inverse transpose; interpolated in object space, then mapped
    no = [interp(nrm, k) for k in range(3)]
    n = _unit(*(minv[0, k] * no[0] + minv[1, k] * no[1] + minv[2, k] * no[2] for k in range(3)))
    tb = None
    if tangents:
        to = [interp(tan, k) for k in range(3)]
        tw = [m[k, 0] * to[0] + m[k, 1] * to[1] + m[k, 2] * to[2] for k in range(3)]
        tt, bb = _tangent_frame(n, tw)
        sign = tan[3][vi[0]]
        tb = (tt, tuple(sign * x for x in bb))
    coords = (interp(uvs, 0), interp(uvs, 1)) if uv else None
    p = tuple(eye[k] + t * d[k] for k in range(3))
    return _finish({}, covered, t, n, p, tb, coords, tangents)


class MeshBins:
    """A mesh's triangle setup and tile bins for one view: the first half of :func:`rasterize`."""

    def __init__(self, mesh: Mesh, camera: Camera, m: np.ndarray, size, *, tangents: bool, uv: bool,
                 dtype=np.float32, capacity: int = 0, cull: bool = True, exact: bool = False):
        self.arrays = mesh_arrays(mesh, dtype, tangents, uv)
        self.cam = jnp.asarray(camera_array(camera, size, dtype))
        self.m = jnp.asarray(m, dtype)
        self.minv = jnp.asarray(_inverse(m), dtype)
        self.size, self.tangents, self.uv = tuple(size), tangents, uv
        a = self.arrays
        visible, box, self.coef, self.pw = _setup(a.v, a.f, self.cam, self.m, size=self.size, cull=cull)
        self.table, self.item_tile, _, self.tiles = bin_triangles(np.asarray(visible), np.asarray(box), a.n_faces,
                                                                   size, capacity, exact=exact)

    @property
    def capacity(self) -> int:
        return len(self.table)

    def raster(self, tiles: np.ndarray):
        """Planes over ``tiles`` (sorted, padded; a superset of ``self.tiles``)."""
        n_tiles = tile_grid(self.size)[2]
        seg = np.searchsorted(tiles, self.item_tile).astype(np.int32)
        seg[self.item_tile == n_tiles] = len(tiles)  # padding items: the dropped segment
        a = self.arrays
        return _raster(jnp.asarray(self.table), jnp.asarray(seg), self.coef, self.pw, a.f, a.n, a.t, a.uv,
                       self.cam, self.m, self.minv, jnp.asarray(tiles), size=self.size, tangents=self.tangents,
                       uv=self.uv)


def rasterize(mesh: Mesh, camera: Camera, m: np.ndarray, size, *, tangents: bool, uv: bool,
              dtype=np.float32, capacity: int = 0, tile_capacity: int = 0, cull: bool = True,
              exact: bool = False):
    """Rasterize a mesh placed by the 3x4 matrix ``m`` over its own tiles: (planes, tiles, items capacity).

    ``cull`` and ``exact`` switch skips off, for the benchmark (see :func:`bin_triangles`).
    """
    bins = MeshBins(mesh, camera, m, size, tangents=tangents, uv=uv, dtype=dtype, capacity=capacity,
                    cull=cull, exact=exact)
    tiles = pad_tiles(bins.tiles, size, tile_capacity, exact)
    return bins.raster(tiles), tiles, bins.capacity

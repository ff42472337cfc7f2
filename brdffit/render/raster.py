"""Geometry kernels: analytic ray casting of spheres and planes, and a tiled rasterizer for meshes.

Every kernel writes struct-of-arrays planes, one ``[H, W]`` array per
component (measured 3-10x faster in XLA on CPU than ``[..., 3]`` arrays), and
takes camera and object transform as traced arrays, so a camera or object move
never recompiles.  Output planes of one object::

    t                      ray distance to the hit (inf where missed), for depth compositing
    mask                   coverage
    nx ny nz, px py pz     normal and position (world)
    tx ty tz, bx by bz     tangent and bitangent (only when tangents are needed)
    u v                    texture coordinates (only for textured objects; consumed by the G-buffer)

Mesh rasterization (the thesis renders meshes by rasterization, too):

1. triangle setup (JAX): vertices to screen space; triangles facing away,
   behind the near plane, outside the view or between pixel centres are culled;
   normalized edge functions and a screen-linear 1/depth plane per triangle;
2. binning (numpy): each surviving triangle goes to the 8x8 tiles its
   bounding box overlaps; each tile's list is cut into work items of
   ``ITEM`` triangles, so tiles with no coverage cost nothing and crowded
   tiles cost in proportion to their triangles;
3. one dense fixed-shape kernel (JAX): items x ITEM triangles x 64 pixels,
   depth test by a max over packed (1/depth, triangle) int64 keys, items
   merged per tile with a sorted segment max;
4. resolve (JAX): per pixel, the winning triangle's attributes, with
   perspective-correct barycentrics from a ray-triangle intersection
   (Moller and Trumbore 1997).

The number of items varies with the view, so its capacity is bucketed (four
sizes per octave) and a caller may pass the previous capacity back in:
the shapes, and so the compiled kernels, stay the same from frame to frame.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from ._compile import counted
from .scene import Camera, Mesh, Plane, Sphere

#: tile side in pixels
TILE = 8
#: triangles per work item of the tile kernel (measured: see benchmarks/render_speed.py)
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


def _rays(cam, h, w, dtype):
    """Unit primary-ray directions through the pixel centres, three [h, w] planes."""
    j = jax.lax.broadcasted_iota(dtype, (h, w), 0)
    i = jax.lax.broadcasted_iota(dtype, (h, w), 1)
    sx = (i + 0.5) * (2.0 / w) - 1.0
    sy = 1.0 - (j + 0.5) * (2.0 / h)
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
@functools.partial(jax.jit, static_argnames=("kind", "size", "tangents", "uv"))
@counted("cast")
def _cast(cam, m, minv, extent, *, kind, size, tangents, uv):
    w, h = size
    dtype = cam.dtype
    d = _rays(cam, h, w, dtype)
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
        hit = hit & (t > 0)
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
        hit = ok & (t > 0) & (jnp.abs(xo) <= half) & (jnp.abs(zo) <= half)
        n0 = _unit(minv[1, 0], minv[1, 1], minv[1, 2])
        facing = _dot(n0, d) > 0  # shade the side the camera sees
        n = tuple(jnp.where(facing, -c, c) for c in n0)
        tb = None
        if tangents:
            tb = _tangent_frame(n, tuple(jnp.broadcast_to(m[k, 0], t.shape) for k in range(3)))
        coords = (xo / extent + 0.5, 0.5 - zo / extent) if uv else None
    p = tuple(eye[k] + t * d[k] for k in range(3))
    return _finish(out, hit, t, n, p, tb, coords, tangents)


def cast(shape: Sphere | Plane, camera: Camera, m: np.ndarray, size, *, tangents: bool, uv: bool, dtype=np.float32):
    """Ray cast one analytic shape placed by the 3x4 matrix ``m``."""
    kind = "sphere" if isinstance(shape, Sphere) else "plane"
    extent = shape.radius if kind == "sphere" else shape.size
    m4 = np.vstack([m, [0.0, 0.0, 0.0, 1.0]])
    minv = np.linalg.inv(m4)[:3, :3]
    return _cast(jnp.asarray(camera_array(camera, size, dtype)), jnp.asarray(m, dtype), jnp.asarray(minv, dtype),
                 jnp.asarray(extent, dtype), kind=kind, size=tuple(size), tangents=tangents, uv=uv)


# --- meshes ----------------------------------------------------------------------
class MeshArrays:
    """A mesh's arrays on the device, SoA, with one dummy vertex and face appended (index V, F).

    Padding entries are where empty table slots and uncovered pixels point, so
    every gather is in bounds.
    """

    def __init__(self, mesh: Mesh, dtype, tangents: bool, uv: bool):
        v, f = mesh.vertices, mesh.faces

        def soa(a, fill=0.0):
            a = np.concatenate([a, np.full((1, a.shape[1]), fill, a.dtype)], axis=0)
            return jnp.asarray(np.ascontiguousarray(a.T), dtype)

        self.n_faces = len(f)
        self.v = soa(v)
        self.n = soa(mesh.normals)
        self.f = jnp.asarray(np.ascontiguousarray(np.concatenate([f, [[len(v)] * 3]]).T), jnp.int32)
        self.t = soa(mesh.vertex_tangents) if tangents else None
        self.uv = soa(mesh.uvs) if uv else None


def mesh_arrays(mesh: Mesh, dtype, tangents: bool, uv: bool) -> MeshArrays:
    key = (np.dtype(dtype).name, tangents, uv)
    cache = mesh._cache.setdefault("device", {})
    if key not in cache:
        cache[key] = MeshArrays(mesh, dtype, tangents, uv)
    return cache[key]


@functools.partial(jax.jit, static_argnames=("size",))
@counted("mesh_setup")
def _setup(v, f, cam, m, *, size):
    """Per-vertex world and screen positions; per-triangle edge planes, cull flags, tile boxes."""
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
    x0, y0 = jnp.maximum(x0, 0.0), jnp.maximum(y0, 0.0)
    x1, y1 = jnp.minimum(x1, w - 1.0), jnp.minimum(y1, h - 1.0)
    visible = front & near & ok_area & (x0 <= x1) & (y0 <= y1)
    box = jnp.stack([x0, x1, y0, y1]).astype(jnp.int32) // TILE

    def pad(a, fill):
        return jnp.concatenate([a, jnp.full((1,), fill, a.dtype)])

    # the dummy triangle F never passes the inside test: lambda0 = 1 + (x - 1e9) < 0 on screen
    coef = jnp.stack([pad(X0, 1e9), pad(Y0, 0.0), pad(a0, 1.0), pad(b0, 0.0), pad(a1, 0.0), pad(b1, 0.0),
                      pad(z0, 0.0), pad(za, 0.0), pad(zb, 0.0)])
    return visible, box, coef, jnp.stack(pw)


def bin_triangles(visible: np.ndarray, box: np.ndarray, n_faces: int, size, capacity: int = 0):
    """Tile lists as fixed-shape work items: (table [items, ITEM] of triangles, tile of each item).

    Returns (table, item_tile, needed): empty slots point at the dummy triangle
    ``n_faces``, padding items at the dummy tile ``n_tiles``.
    """
    w, h = size
    ntx, nty = -(-w // TILE), -(-h // TILE)
    n_tiles = ntx * nty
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
    cap = bucket(max(needed, capacity))
    item_start = np.cumsum(items) - items
    tile_start = np.cumsum(per_tile) - per_tile
    rank = np.arange(len(tile)) - tile_start[tile]
    table = np.full((cap, ITEM), n_faces, np.int32)
    table[item_start[tile] + rank // ITEM, rank % ITEM] = pair_tri
    item_tile = np.full(cap, n_tiles, np.int32)
    item_tile[:needed] = np.repeat(np.arange(n_tiles, dtype=np.int32), items)
    return table, item_tile, needed


@functools.partial(jax.jit, static_argnames=("size", "tangents", "uv"))
@counted("mesh_raster")
def _raster(table, item_tile, coef, pw, f, nrm, tan, uvs, cam, m, minv, *, size, tangents, uv):
    w, h = size
    dtype = cam.dtype
    ntx, nty = -(-w // TILE), -(-h // TILE)
    n_tiles = ntx * nty
    n_faces = f.shape[1] - 1
    # --- depth test: items x ITEM triangles x 64 pixels ---
    ty_, tx_ = item_tile // ntx, item_tile % ntx
    lane = jnp.arange(TILE * TILE)
    px = (tx_[:, None] * TILE + lane[None, :] % TILE).astype(jnp.float32)[:, None, :] + 0.5
    py = (ty_[:, None] * TILE + lane[None, :] // TILE).astype(jnp.float32)[:, None, :] + 0.5
    c = coef.astype(jnp.float32)[:, table][..., None]  # [9, items, ITEM, 1]
    dx, dy = px - c[0], py - c[1]
    l0 = 1.0 + c[2] * dx + c[3] * dy
    l1 = c[4] * dx + c[5] * dy
    inside = (l0 >= -EDGE_EPS) & (l1 >= -EDGE_EPS) & (l0 + l1 <= 1.0 + EDGE_EPS)
    z = c[6] + c[7] * dx + c[8] * dy  # 1/depth: larger is nearer
    bits = jax.lax.bitcast_convert_type(jnp.maximum(z, 0.0), jnp.int32).astype(jnp.int64)
    key = jnp.where(inside, (bits << 32) | table[..., None].astype(jnp.int64), 0)
    key = jax.ops.segment_max(jnp.max(key, axis=1), item_tile, num_segments=n_tiles + 1,
                              indices_are_sorted=True)[:n_tiles]
    key = key.reshape(nty, ntx, TILE, TILE).transpose(0, 2, 1, 3).reshape(nty * TILE, ntx * TILE)[:h, :w]
    covered = key > 0
    tri = jnp.where(covered, (key & 0xFFFFFFFF).astype(jnp.int32), n_faces)
    # --- resolve: the winning triangle's attributes at each pixel ---
    d = _rays(cam, h, w, dtype)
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


def rasterize(mesh: Mesh, camera: Camera, m: np.ndarray, size, *, tangents: bool, uv: bool,
              dtype=np.float32, capacity: int = 0):
    """Rasterize a mesh placed by the 3x4 matrix ``m``; returns (planes, items capacity used)."""
    arrays = mesh_arrays(mesh, dtype, tangents, uv)
    cam = jnp.asarray(camera_array(camera, size, dtype))
    mj = jnp.asarray(m, dtype)
    minv = jnp.asarray(np.linalg.inv(np.vstack([m, [0.0, 0.0, 0.0, 1.0]]))[:3, :3], dtype)
    visible, box, coef, pw = _setup(arrays.v, arrays.f, cam, mj, size=tuple(size))
    table, item_tile, _ = bin_triangles(np.asarray(visible), np.asarray(box), arrays.n_faces, size, capacity)
    planes = _raster(jnp.asarray(table), jnp.asarray(item_tile), coef, pw, arrays.f, arrays.n, arrays.t,
                     arrays.uv, cam, mj, minv, size=tuple(size), tangents=tangents, uv=uv)
    return planes, len(table)

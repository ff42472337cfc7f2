"""Frame times of the deferred preview renderer, and what each of its skips saves.

    .venv/bin/python benchmarks/render_speed.py [--size 512] [--repeat 25] [--cache]

Measures, on this machine's CPU after the first compile: a 512x512 sphere
with 4 lights, an 80,000-triangle OBJ (a torus, written and read back as OBJ),
a re-shade of a cached G-buffer, the first frame's compile time, and the
writing of PNG and EXR files.  Then each skip against doing it all, both
measured in the same run, interleaved: tangent targets off for an isotropic
model, empty tiles skipped, triangles facing away or outside the view culled,
unreachable lights culled, fixed shapes across camera moves (no recompiles),
and the lighting pass at 16 lights; then the lighting pass of every model.

Times are the minimum and the median of ``--repeat`` runs: on a shared
machine the minimum is the cost of the work, the median what a user sees.
The persistent XLA cache is off unless ``--cache`` (compile times are real).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

if "--cache" not in sys.argv:
    os.environ["BRDFFIT_NO_CACHE"] = "1"

import jax  # noqa: E402
import numpy as np  # noqa: E402

import brdffit  # noqa: E402
from brdffit.bench import timeit  # noqa: E402
from brdffit.render import (TRACES, Camera, DirectionalLight, Needs, Object, Plane, PointLight, Renderer,  # noqa: E402
                            Scene, Transform, compile_count, default_lights, geometry_pass, lighting_pass, load_obj,
                            tonemap, write_exr, write_obj, write_png)
from brdffit.render import raster  # noqa: E402

PARAMS = {"kd": [0.5, 0.1, 0.1], "f0": 0.04, "roughness": 0.3}  # the fit file of the issue
MODEL = "cook_torrance"


def ready(x):
    return jax.block_until_ready(x.planes if hasattr(x, "planes") else x)


def row(label: str, t, extra: str = "") -> None:
    print(f"  {label:<52} {t[0]:8.2f} ms  (median {t[1]:7.2f})  {extra}")


def ratio(label: str, res: dict, on: str, off: str) -> None:
    row(f"{label}: skip on", res[on])
    row(f"{label}: doing it all", res[off], f"-> saves {res[off][0] / res[on][0]:.2f}x (min), "
                                             f"{res[off][1] / res[on][1]:.2f}x (median)")


def orbiting(cams):
    state = {"k": 0}

    def next_cam():
        state["k"] = (state["k"] + 1) % len(cams)
        return cams[state["k"]]

    return next_cam


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--repeat", type=int, default=25)
    ap.add_argument("--cache", action="store_true", help="keep the persistent XLA cache on")
    args = ap.parse_args(argv)
    S = (args.size, args.size)
    R = args.repeat
    cam = Camera(eye=(0.0, 0.6, 3.4), fov=40.0)
    cams = [cam.orbit(yaw=7.5 * k, pitch=2.0 * np.sin(k)) for k in range(24)]
    lights = default_lights()
    print(f"brdffit render benchmark: {S[0]}x{S[1]}, {os.cpu_count()} CPUs, jax {jax.__version__}, "
          f"{jax.devices()[0].platform}; model {MODEL}, 4 lights")

    # --- first frame and steady frames: sphere -------------------------------------------
    print("\nsphere (analytic ray cast)")
    r = Renderer("sphere", cam, S)
    t0 = time.perf_counter()
    ready(r.render(MODEL, PARAMS, lights))
    first = time.perf_counter() - t0
    print(f"  first frame (compiles {r.compiles} kernels)                      {first * 1e3:8.1f} ms")
    nxt = orbiting(cams)
    tonemap(r.render(MODEL, PARAMS, lights).planes)  # compile the tone curve outside the count
    c0 = compile_count()
    res = timeit({
        "frame": lambda: ready(r.render(MODEL, PARAMS, lights, camera=nxt())),
        "reshade": lambda: ready(r.render(MODEL, {**PARAMS, "roughness": np.random.uniform(0.1, 0.9)}, lights)),
        "frame+tonemap": lambda: tonemap(r.render(MODEL, PARAMS, lights, camera=nxt()).planes),
    }, R)
    row("frame: geometry + lighting (camera moves each frame)", res["frame"], "bar: 25 ms")
    row("re-shade of the cached G-buffer (parameter edit)", res["reshade"], "bar: 10 ms")
    row("frame + tone mapping to sRGB uint8", res["frame+tonemap"])
    print(f"  compiles after the first frame: {compile_count() - c0} "
          f"(geometry passes {r.geometry_passes}, lighting passes {r.lighting_passes})")

    # --- an 80,000-triangle OBJ ---------------------------------------------------------------
    import trimesh

    print("\ntorus, 80,000 triangles, as OBJ (tiled rasterizer)")
    tm = trimesh.creation.torus(major_radius=1.0, minor_radius=0.38, major_sections=400, minor_sections=100)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "torus.obj")
        from brdffit.render import Mesh

        write_obj(path, Mesh(tm.vertices, tm.faces, tm.vertex_normals))
        t0 = time.perf_counter()
        mesh = load_obj(path)
        t_load = time.perf_counter() - t0
    print(f"  OBJ read and checked ({len(mesh.faces)} triangles, {len(mesh.vertices)} vertices)   "
          f"{t_load * 1e3:8.1f} ms (once per file)")
    obj = Object(mesh, Transform(rotation=(55.0, 0.0, 20.0)))
    scene = Scene((obj,))
    rm = Renderer(scene, cam, S)
    c0 = compile_count()
    t0 = time.perf_counter()
    ready(rm.render(MODEL, PARAMS, lights))
    first_mesh = time.perf_counter() - t0
    first_compiles = compile_count() - c0
    print(f"  first frame (compiles {first_compiles} kernels)                      {first_mesh * 1e3:8.1f} ms")
    nxt = orbiting(cams)
    for c in cams:  # one orbit: capacities settle (at most a few compiles, then none)
        ready(rm.render(MODEL, PARAMS, lights, camera=c))
    print(f"  compiles during the first orbit of 24 camera moves: {compile_count() - c0 - first_compiles}")
    c1 = compile_count()
    m = obj.transform.matrix()
    arrays = raster.mesh_arrays(mesh, np.float32, False, False)
    cj = jax.numpy.asarray(raster.camera_array(cam, S))
    mj = jax.numpy.asarray(m, np.float32)
    setup = raster._setup(arrays.v, arrays.f, cj, mj, size=S, cull=True)
    vis, box = np.asarray(setup[0]), np.asarray(setup[1])
    res = timeit({
        "frame": lambda: ready(rm.render(MODEL, PARAMS, lights, camera=nxt())),
        "geometry": lambda: ready(geometry_pass(scene, cam, S, capacities=rm.capacities,
                                                tile_capacity=rm.tile_capacity).planes),
        "setup": lambda: jax.block_until_ready(raster._setup(arrays.v, arrays.f, cj, mj, size=S, cull=True)),
        "binning": lambda: raster.bin_triangles(vis, box, arrays.n_faces, S),
        "lighting": lambda: ready(lighting_pass(rm.gbuffer, MODEL, PARAMS, lights)),
    }, R)
    row("frame: geometry + lighting (camera moves each frame)", res["frame"], "bar: 50 ms")
    row("  geometry pass", res["geometry"])
    row("    triangle setup (JAX)", res["setup"], f"{int(vis.sum())} triangles survive culling")
    row("    binning to 8x8 tiles (numpy)", res["binning"])
    row("  lighting pass", res["lighting"], f"coverage {rm.gbuffer.coverage:.0%}")
    print(f"  compiles after the first orbit: {compile_count() - c1}")

    # --- skips against doing it all -------------------------------------------------------------
    print("\nskips, each against doing it all (same run, interleaved)")
    iso = Needs()
    res = timeit({
        "sphere off": lambda: ready(geometry_pass("sphere", cam, S, iso).planes),
        "sphere all": lambda: ready(geometry_pass("sphere", cam, S, Needs(tangents=True)).planes),
        "mesh off": lambda: ready(geometry_pass(scene, cam, S, iso, capacities=rm.capacities,
                                                tile_capacity=rm.tile_capacity).planes),
        "mesh all": lambda: ready(geometry_pass(scene, cam, S, Needs(tangents=True), capacities=rm.capacities,
                                                tile_capacity=rm.tile_capacity).planes),
    }, R)
    ratio("tangent targets off (isotropic), sphere G-buffer", res, "sphere off", "sphere all")
    ratio("tangent targets off (isotropic), mesh G-buffer", res, "mesh off", "mesh all")
    gb_iso = geometry_pass("sphere", cam, S, iso)
    gb_tan = geometry_pass("sphere", cam, S, Needs(tangents=True))
    res = timeit({"off": lambda: ready(lighting_pass(gb_iso, MODEL, PARAMS, lights)),
                  "all": lambda: ready(lighting_pass(gb_tan, MODEL, PARAMS, lights))}, R)
    ratio("... and the lighting pass (frame from the normal)", res, "off", "all")

    far = cam.orbit(distance=9.0)
    for label, sc, c in (("sphere", "sphere", cam), ("torus filling the view", scene, cam),
                         ("small torus (camera 9 away)", scene, far)):
        gs = geometry_pass(sc, c, S)
        ga = geometry_pass(sc, c, S, all_tiles=True)
        res = timeit({
            "skip": lambda: ready(lighting_pass(geometry_pass(sc, c, S, tile_capacity=len(gs.tiles)), MODEL,
                                                PARAMS, lights)),
            "all": lambda: ready(lighting_pass(geometry_pass(sc, c, S, all_tiles=True), MODEL, PARAMS, lights)),
        }, R)
        ratio(f"empty tiles skipped, {label}, frame ({gs.tiles_used / gs.n_tiles:.0%} of tiles held)", res,
              "skip", "all")
        res = timeit({"skip": lambda: ready(lighting_pass(gs, MODEL, PARAMS, lights)),
                      "all": lambda: ready(lighting_pass(ga, MODEL, PARAMS, lights))}, R)
        ratio("  ... of which the lighting pass", res, "skip", "all")
    for label, c in (("torus filling the view", cam), ("small torus (camera 9 away)", far)):
        def geo(**kw):
            return lambda: jax.block_until_ready(raster.rasterize(mesh, c, m, S, tangents=False, uv=False, **kw)[0])

        res = timeit({"skip": geo(), "nocull": geo(cull=False)}, R)
        ratio(f"triangles facing away / outside culled, {label}", res, "skip", "nocull")

    plane = Scene((Object(Plane(), Transform(rotation=(60.0, 0.0, 0.0))),))
    gbp = geometry_pass(plane, cam, S)
    two_behind = [PointLight((2.0, 3.0, 3.0), intensity=30.0), DirectionalLight((-0.5, 1.0, 0.8)),
                  PointLight((0.0, -3.0, -2.0), intensity=30.0), DirectionalLight((0.0, -1.0, -0.3))]
    res = timeit({"cull": lambda: ready(lighting_pass(gbp, MODEL, PARAMS, two_behind)),
                  "all": lambda: ready(lighting_pass(gbp, MODEL, PARAMS, two_behind, cull_lights=False))}, R)
    ratio("unreachable lights culled (plane, 2 of 4 behind)", res, "cull", "all")

    # recompilation across camera moves: fixed (bucketed, never shrinking) shapes vs shapes that follow the view
    times = {}
    for policy in ("fixed", "follow"):
        items, tiles = (rm.capacities[0], rm.tile_capacity) if policy == "fixed" else (0, 0)
        c0 = compile_count()
        t0 = time.perf_counter()
        for c in cams:
            planes, t, cap = raster.rasterize(mesh, c, m, S, tangents=False, uv=False, exact=policy == "follow",
                                              capacity=items, tile_capacity=tiles)
            jax.block_until_ready(planes)
            if policy == "fixed":  # the Renderer's rule: capacities never shrink
                items, tiles = max(items, cap), max(tiles, len(t))
        times[policy] = (time.perf_counter() - t0, compile_count() - c0)
    print(f"  24 camera moves, fixed shapes: {times['fixed'][1]:2d} compiles, {times['fixed'][0] * 1e3:8.1f} ms in all")
    print(f"  24 camera moves, shapes follow the view: {times['follow'][1]:2d} compiles, "
          f"{times['follow'][0] * 1e3:8.1f} ms in all -> fixed saves {times['follow'][0] / times['fixed'][0]:.1f}x")

    rng = np.random.default_rng(0)
    many = tuple(PointLight(tuple(rng.normal(size=3) * 2.0 + [0.0, 0.0, 3.0]), intensity=5.0) for _ in range(16))
    res = timeit({"16": lambda: ready(lighting_pass(gb_iso, MODEL, PARAMS, many)),
                  "4": lambda: ready(lighting_pass(gb_iso, MODEL, PARAMS, lights))}, R)
    row("lighting, sphere, 16 lights", res["16"], f"({res['16'][0] / res['4'][0]:.2f}x the 4-light pass)")

    print("\nlighting pass per model (sphere, 4 lights, re-shade)")
    gbt = geometry_pass("sphere", cam, S, Needs(tangents=True))
    for name in brdffit.list_models():
        g = gbt if brdffit.get_model(name).anisotropic else gb_iso
        res = timeit({name: lambda: ready(lighting_pass(g, name, None, lights))}, max(5, R // 3))
        row(name, res[name])

    # --- writing files --------------------------------------------------------------------------------
    print("\nwriting files (512x512 frame)")
    frame = r.render(MODEL, PARAMS, lights)
    rgb8 = tonemap(frame.planes)
    with tempfile.TemporaryDirectory() as tmp:
        fns = {f"png level {lv}": (lambda lv=lv: write_png(os.path.join(tmp, "a.png"), rgb8, compress_level=lv))
               for lv in (1, 6)}
        for half in (False, True):
            for comp in ("none", "zip", "zips", "piz"):
                fns[f"exr {'half' if half else 'float'} {comp}"] = (
                    lambda half=half, comp=comp: write_exr(os.path.join(tmp, "a.exr"), frame.planes, half, comp))
        res = timeit(fns, max(5, R // 3))
        for k, t in res.items():
            fns[k]()
            size = os.path.getsize(os.path.join(tmp, "a.png" if k.startswith("png") else "a.exr"))
            row(k, t, f"{size / 1024:7.0f} KiB")
    print(f"\nkernels traced in this run: {dict(TRACES)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

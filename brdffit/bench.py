"""``brdffit bench``: fits against a scipy baseline, MCMC, renderer and model throughput, in one run.

(Over 400 lines: the grid of fits, the MCMC, renderer and throughput parts and the report writer
are one command's sections, each short.)

Everything is measured in one process, on synthetic data of known truth
(:func:`brdffit.synth.generate`), and written to a folder: ``results.csv``
(the fit grid, one row per configuration), ``mcmc.csv``, ``render.csv``,
``throughput.csv``, ``results.md`` (all tables and the machine) and the plots
``pareto.png`` (held-out error against run time, Pareto front marked) and
``throughput.png``.

The baseline is what a user would otherwise write:
``scipy.optimize.least_squares`` (trf, finite-difference Jacobian) on a plain
numpy implementation of the same formula (:data:`NUMPY_MODELS`), on the same
data, from the same start, in the same process.  Every fit time is also given
as a ratio to it.

Fits run in float64 (the fitter casts to it).  The float32 column is the
largest relative error of a float32 evaluation of the fitted model against its
float64 evaluation on the held-out directions; float32 speed is measured as
model-evaluation throughput.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import platform
import time
from pathlib import Path

import numpy as np


# --- the baseline: plain numpy models -------------------------------------------------------------
def numpy_cook_torrance(x, wi, wo):
    """Cook-Torrance as brdffit's ``cook_torrance`` (x = kd[3], f0[3], roughness), plain numpy."""
    kd, f0, r = x[0:3], x[3:6], x[6]
    h = wi + wo
    h = h / np.linalg.norm(h, axis=-1, keepdims=True)
    nh, ni, no, hv = h[:, 2], wi[:, 2], wo[:, 2], np.sum(h * wo, -1)
    a = r * r
    d = a * a / (np.pi * (nh**2 * (a * a - 1) + 1) ** 2)
    k = (r + 1) ** 2 / 8
    g = ni / (ni * (1 - k) + k) * no / (no * (1 - k) + k)
    f = f0 + (1 - f0) * (1 - hv[:, None]) ** 5
    return kd / np.pi + (d * g / (4 * ni * no))[:, None] * f


def numpy_blinn_phong(x, wi, wo):
    """Blinn-Phong as brdffit's ``blinn_phong`` (x = kd[3], ks[3], exponent), plain numpy."""
    kd, ks, e = x[0:3], x[3:6], x[6]
    h = wi + wo
    h = h / np.linalg.norm(h, axis=-1, keepdims=True)
    return kd / np.pi + ks * np.maximum(h[:, 2:3], 0.0) ** e


#: model -> (numpy function of the flat parameter vector of 3 channels, truth)
NUMPY_MODELS = {
    "cook_torrance": (numpy_cook_torrance, {"kd": [0.5, 0.2, 0.1], "f0": [0.04, 0.05, 0.06], "roughness": 0.3}),
    "blinn_phong": (numpy_blinn_phong, {"kd": [0.3, 0.2, 0.1], "ks": [2.0, 1.5, 1.0], "exponent": 40.0}),
}


@dataclasses.dataclass(frozen=True)
class Grid:
    """What a bench run measures; :data:`QUICK` and :data:`FULL` are the two of the CLI."""

    models: tuple = ("cook_torrance", "blinn_phong")
    optimizers: tuple = ("auto", "lm", "optimistix-lm", "scipy-trf")
    sizes: tuple = (100, 1000, 10_000, 100_000)
    noises: tuple = (0.01, 0.05)
    repeat: int = 2
    heldout: int = 5000
    walkers: int = 32
    mcmc_steps: int = 1000
    effective: int = 1000
    render_size: int = 512
    render_repeat: int = 10
    throughput_n: int = 1 << 20
    throughput_models: tuple | None = None  # None: every registered model


QUICK = Grid(models=("cook_torrance",), optimizers=("auto", "lm"), sizes=(300, 3000), noises=(0.01,), repeat=1,
             heldout=2000, walkers=16, mcmc_steps=300, render_size=128, render_repeat=3, throughput_n=1 << 16,
             throughput_models=("lambert", "cook_torrance", "ggx"))
FULL = Grid()

FIT_COLUMNS = ("model", "method", "n_samples", "noise", "dtype", "compile_s", "run_s", "iterations", "param_err",
               "heldout_err", "float32_eval_err", "baseline_run_s", "run_vs_baseline", "total_vs_baseline",
               "diff_vs_baseline", "converged")
BASELINE = "scipy+numpy (baseline)"


def best_time(fn, repeat: int) -> tuple[float, object]:
    """Smallest wall time of ``repeat`` calls, and the last result."""
    out, ts = None, []
    for _ in range(max(repeat, 1)):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return min(ts), out


def timeit(fns: dict, repeat: int) -> dict:
    """Interleaved runs of each callable after one warm-up call: name -> (min ms, median ms)."""
    for f in fns.values():
        f()
    ts = {k: [] for k in fns}
    for _ in range(repeat):
        for k, f in fns.items():
            t0 = time.perf_counter()
            f()
            ts[k].append(time.perf_counter() - t0)
    return {k: (1e3 * min(v), 1e3 * float(np.median(v))) for k, v in ts.items()}


# --- fits -------------------------------------------------------------------------------------------------
def _data(model, truth, n, noise, seed):
    from . import synth

    s, _ = synth.generate(model, truth, "hemisphere", seed=seed, noise=synth.Instrument(gain=noise, floor=1e-4),
                          n=n)
    return s


def _heldout(n, seed):
    from . import synth

    return synth.hemisphere(np.random.default_rng(seed), n=n)


def _eval_flat(model, x, wi, wo, dtype=np.float64):
    from .models import get_model
    from .params import Layout

    m = get_model(model)
    p = {k: np.asarray(v, dtype) for k, v in Layout(m, 3).unflatten(np.asarray(x, np.float64)).items()}
    return np.asarray(m.eval(p, wi.astype(dtype), wo.astype(dtype)), np.float64)


def baseline_fit(model: str, samples, x0) -> tuple[np.ndarray, int]:
    """``scipy.optimize.least_squares`` (trf, 2-point Jacobian) on the numpy model; (x, Jacobian evaluations)."""
    from scipy.optimize import least_squares

    from .models import get_model
    from .params import Layout

    fn = NUMPY_MODELS[model][0]
    layout = Layout(get_model(model), 3)
    sigma = samples.sigma if samples.sigma is not None else np.ones_like(samples.values)
    res = least_squares(lambda x: ((fn(x, samples.wi, samples.wo) - samples.values) / sigma).ravel(), x0,
                        bounds=(layout.lower, layout.upper), method="trf")
    return res.x, int(res.njev or res.nfev)


def fit_grid(grid: Grid, progress: bool = True) -> list[dict]:
    """One row per (model, method, sample count, noise): times, iterations, errors, ratios to the baseline."""
    from .fitting import fit
    from .models import get_model
    from .params import Layout
    from .progress import Progress
    from .stress import param_error

    rows = []
    total = len(grid.models) * len(grid.sizes) * len(grid.noises) * (len(grid.optimizers) + 1)
    bar = Progress(total, "bench: fits", "fit", enabled=progress)
    for model in grid.models:
        m = get_model(model)
        truth = NUMPY_MODELS[model][1]
        layout = Layout(m, 3)
        start = m.defaults()
        x0 = np.clip(_truth_x(model, start), layout.lower, layout.upper)
        wi_h, wo_h = _heldout(grid.heldout, 999)
        f_true = _eval_flat(model, _truth_x(model, truth), wi_h, wo_h)

        def scores(x):
            f = _eval_flat(model, x, wi_h, wo_h)
            f32 = _eval_flat(model, x, wi_h, wo_h, np.float32)
            return (float(np.sqrt(np.mean((f - f_true) ** 2)) / np.sqrt(np.mean(f_true**2))),
                    float(np.max(np.abs(f32 - f) / np.maximum(np.abs(f), 1e-6))))

        for n in grid.sizes:
            for noise in grid.noises:
                s = _data(model, truth, n, noise, seed=n)
                t_base, (xb, it_b) = best_time(lambda: baseline_fit(model, s, x0), grid.repeat)
                held, f32e = scores(xb)
                rows.append({"model": model, "method": BASELINE, "n_samples": n, "noise": noise, "dtype": "float64",
                             "compile_s": 0.0, "run_s": t_base, "iterations": it_b,
                             "param_err": param_error(model, 3, xb, truth), "heldout_err": held,
                             "float32_eval_err": f32e, "baseline_run_s": t_base, "run_vs_baseline": 1.0,
                             "total_vs_baseline": 1.0, "diff_vs_baseline": 0.0, "converged": True})
                bar.update()
                for opt in grid.optimizers:
                    t0 = time.perf_counter()
                    fit(s, model, optimizer=opt, x0=start)
                    first = time.perf_counter() - t0
                    t_run, r = best_time(lambda: fit(s, model, optimizer=opt, x0=start), grid.repeat)
                    held, f32e = scores(r.x)
                    diff = float(np.max(np.abs(r.x - xb) / np.maximum(np.abs(xb), 0.02)))
                    rows.append({"model": model, "method": opt, "n_samples": n, "noise": noise, "dtype": "float64",
                                 "compile_s": max(first - t_run, 0.0), "run_s": t_run, "iterations": r.iterations,
                                 "param_err": param_error(model, 3, r.x, truth), "heldout_err": held,
                                 "float32_eval_err": f32e, "baseline_run_s": t_base,
                                 "run_vs_baseline": t_run / t_base, "total_vs_baseline": first / t_base,
                                 "diff_vs_baseline": diff, "converged": r.converged})
                    bar.update()
    bar.close()
    return rows


def _truth_x(model, truth):
    from .stress import truth_vector

    return truth_vector(model, 3, truth)


def pareto_front(times, errors) -> np.ndarray:
    """Mask of the points no other point beats in both time and error (smaller is better)."""
    t, e = np.asarray(times, float), np.asarray(errors, float)
    keep = np.ones(len(t), bool)
    for i in range(len(t)):
        keep[i] = not np.any((t <= t[i]) & (e <= e[i]) & ((t < t[i]) | (e < e[i])))
    return keep


# --- MCMC ----------------------------------------------------------------------------------------------------
def mcmc_bench(grid: Grid) -> list[dict]:
    """Log-probability evaluations per second (vectorized, per walker, model alone) and time to effective samples."""
    from . import mcmc
    from .fitting import fit

    model = "cook_torrance"
    s = _data(model, NUMPY_MODELS[model][1], 1000, 0.01, seed=7)
    r = fit(s, model)
    lp = mcmc.logprob_benchmark(s, r, walkers=grid.walkers, repeat=20)
    mcmc.sample(s, r, walkers=grid.walkers, steps=20, progress=False)  # compile outside the timing
    post = mcmc.sample(s, r, walkers=grid.walkers, steps=grid.mcmc_steps, progress=False)
    mc = post.mcmc
    tau = max((t for t in mc["autocorr_time"] if t is not None), default=math.nan)
    n_eff = grid.walkers * (mc["steps"] - mc["burn_in"]) / tau if tau > 0 else math.nan
    per_eff = mc["seconds"] / n_eff
    return [{"model": model, "n_samples": s.n, "walkers": grid.walkers, "logprob_per_s_vectorized": lp["vectorized"],
             "logprob_per_s_per_walker": lp["per_walker"], "model_only_per_s": lp["model_only"],
             "vectorized_vs_limit": lp["vectorized"] / lp["model_only"], "steps": mc["steps"],
             "autocorr_time_max": tau, "effective_samples": n_eff, "sampling_s": mc["seconds"],
             f"s_to_{grid.effective}_effective": per_eff * grid.effective, "long_enough": mc["long_enough"]}]


# --- renderer ------------------------------------------------------------------------------------------------
def torus_mesh(faces: int = 80_000):
    """A torus of ``faces`` triangles (trimesh), as a renderer Mesh."""
    import trimesh

    from .render import Mesh

    minor = 100
    tm = trimesh.creation.torus(major_radius=1.0, minor_radius=0.38, major_sections=faces // (2 * minor),
                                minor_sections=minor)
    return Mesh(tm.vertices, tm.faces, tm.vertex_normals)


def render_bench(grid: Grid) -> list[dict]:
    """Frame times (geometry + lighting, camera moving) of the sphere and an 80k-triangle torus, skips on and off.

    "Skips on" is the renderer as shipped: tangent targets only for anisotropic
    models, empty tiles skipped, unreachable lights culled, back-facing and
    off-screen triangles culled.  "Skips off" writes tangents, shades every
    tile and every light (triangle culling is not switchable from
    ``geometry_pass`` and stays on).
    """
    import jax

    from .render import Camera, Needs, Object, Renderer, Scene, Transform, default_lights, geometry_pass, lighting_pass

    model, params = "cook_torrance", {"kd": [0.5, 0.1, 0.1], "f0": 0.04, "roughness": 0.3}
    size = (grid.render_size, grid.render_size)
    cam = Camera(eye=(0.0, 0.6, 3.4), fov=40.0)
    cams = [cam.orbit(yaw=7.5 * k, pitch=2.0 * np.sin(k)) for k in range(24)]
    lights = default_lights()
    mesh = torus_mesh()
    rows = []
    for label, scene in (("sphere", "sphere"), (f"torus, {len(mesh.faces)} triangles",
                                                Scene((Object(mesh, Transform(rotation=(55.0, 0.0, 20.0))),)))):
        r = Renderer(scene, cam, size)
        t0 = time.perf_counter()
        jax.block_until_ready(r.render(model, params, lights).planes)
        first = time.perf_counter() - t0
        for c in cams:  # capacities settle over one orbit
            jax.block_until_ready(r.render(model, params, lights, camera=c).planes)
        state = {"k": 0}

        def nxt():
            state["k"] = (state["k"] + 1) % len(cams)
            return cams[state["k"]]

        def no_skips():
            g = geometry_pass(r.scene, nxt(), size, Needs(tangents=True), capacities=r.capacities or None,
                              tile_capacity=r.tile_capacity, all_tiles=True)
            return jax.block_until_ready(lighting_pass(g, model, params, lights, cull_lights=False).planes)

        res = timeit({"on": lambda: jax.block_until_ready(r.render(model, params, lights, camera=nxt()).planes),
                      "off": no_skips}, grid.render_repeat)
        rows.append({"scene": label, "size": f"{size[0]}x{size[1]}", "first_frame_ms": 1e3 * first,
                     "skips_on_ms": res["on"][0], "skips_on_median_ms": res["on"][1], "skips_off_ms": res["off"][0],
                     "skips_off_median_ms": res["off"][1], "saving": res["off"][0] / res["on"][0]})
    return rows


# --- model throughput -----------------------------------------------------------------------------------------
def elementwise_peak(n: int, dtype) -> float:
    """Elements per second of the least work any model evaluation does: read two directions, write one value.

    One fused kernel, ``ix ox + iy oy + iz oz`` over six arrays of ``n``
    (struct of arrays, as ``eval_soa`` takes them): this machine's
    elementwise limit for a BRDF evaluation, memory bound on a CPU.
    """
    import jax
    import jax.numpy as jnp

    rng = np.random.default_rng(0)
    c = [jnp.asarray(rng.uniform(0.1, 1.0, n), dtype) for _ in range(6)]
    f = jax.jit(lambda a, b, c, d, e, g: a * d + b * e + c * g)
    f(*c).block_until_ready()
    t, _ = best_time(lambda: f(*c).block_until_ready(), 10)
    return n / t


def throughput_bench(grid: Grid) -> list[dict]:
    """Model evaluations per second, float32 and float64, next to the elementwise peak of the same dtype."""
    import jax
    import jax.numpy as jnp

    from .models import get_model, list_models

    n = grid.throughput_n
    rng = np.random.default_rng(0)
    dirs = [synth_dirs(rng, n) for _ in range(2)]
    rows = []
    for dtype in (np.float32, np.float64):
        peak = elementwise_peak(n, dtype)
        comps = [jnp.asarray(w[:, k], dtype) for w in dirs for k in range(3)]
        for name in grid.throughput_models or list_models():
            m = get_model(name)
            p = {k: jnp.asarray(v, dtype) for k, v in m.defaults().items()}
            f = jax.jit(lambda p, *c, m=m: m.eval_soa(p, *c))
            f(p, *comps).block_until_ready()
            t, _ = best_time(lambda: f(p, *comps).block_until_ready(), 5)
            rows.append({"model": name, "dtype": np.dtype(dtype).name, "n": n, "evals_per_s": n / t,
                         "elementwise_peak_per_s": peak, "peak_over_model": peak * t / n})
    return rows


def synth_dirs(rng, n):
    """``n`` directions uniform on the upper hemisphere, (n, 3)."""
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v[:, 2] = np.abs(v[:, 2])
    return v


# --- the run and its outputs ------------------------------------------------------------------------------------
def machine() -> dict:
    """The machine and versions a run used."""
    import jax
    import scipy

    from . import __version__

    return {"brdffit": __version__, "python": platform.python_version(), "jax": jax.__version__,
            "numpy": np.__version__, "scipy": scipy.__version__, "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
            "device": str(jax.devices()[0]), "xla_cache": "off" if os.environ.get("BRDFFIT_NO_CACHE") else "on",
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def to_csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})
    return buf.getvalue()


def to_markdown(rows: list[dict]) -> str:
    cols = list(rows[0])
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(_fmt(r[c]) for c in cols) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def plot_pareto(rows: list[dict], path) -> None:
    """Held-out error against run time, one point per configuration, the Pareto front marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .atomic import atomic_path

    t = np.array([r["run_s"] for r in rows])
    e = np.maximum(np.array([r["heldout_err"] for r in rows]), 1e-12)
    front = pareto_front(t, e)
    fig, ax = plt.subplots(figsize=(6.4, 4.4), dpi=90)
    methods = list(dict.fromkeys(r["method"] for r in rows))
    markers = "o^sDvP*X"
    for k, meth in enumerate(methods):
        sel = np.array([r["method"] == meth for r in rows])
        ax.scatter(t[sel], e[sel], s=22, marker=markers[k % len(markers)], label=meth, alpha=0.8)
    order = np.argsort(t[front])
    ax.plot(t[front][order], e[front][order], "k-", lw=1, drawstyle="steps-post", label="Pareto front")
    ax.scatter(t[front], e[front], s=80, facecolors="none", edgecolors="k")
    ax.set(xscale="log", yscale="log", xlabel="warm fit time, s", ylabel="held-out relative RMS error",
           title="error against time, one point per configuration")
    ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)


def plot_throughput(rows: list[dict], path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .atomic import atomic_path

    names = list(dict.fromkeys(r["model"] for r in rows))
    fig, ax = plt.subplots(figsize=(6.4, 0.25 * len(names) + 1.6), dpi=90)
    y = np.arange(len(names))
    for k, dt in enumerate(("float32", "float64")):
        v = [next(r["evals_per_s"] for r in rows if r["model"] == nm and r["dtype"] == dt) for nm in names]
        ax.barh(y + 0.4 * k, v, height=0.4, label=dt)
        peak = next(r["elementwise_peak_per_s"] for r in rows if r["dtype"] == dt)
        ax.axvline(peak, ls="--", color=f"C{k}", lw=1, label=f"elementwise peak, {dt}")
    ax.set(yticks=y + 0.2, yticklabels=names, xscale="log", xlabel="evaluations per second")
    ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)


def run(out_dir, quick: bool = False, progress: bool = True, grid: Grid | None = None) -> dict:
    """Run the benchmark into ``out_dir``; returns ``{section: rows}`` and the machine."""
    from .atomic import write_text
    from .progress import track

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    grid = grid or (QUICK if quick else FULL)
    t0 = time.perf_counter()
    res = {"fits": fit_grid(grid, progress)}
    steps = [("mcmc", mcmc_bench), ("render", render_bench), ("throughput", throughput_bench)]
    for name, fn in track(steps, "bench: mcmc, render, throughput", "stage", enabled=progress):
        res[name] = fn(grid)
    res["machine"] = {**machine(), "grid": "quick" if grid == QUICK else ("full" if grid == FULL else "custom"),
                      "seconds": round(time.perf_counter() - t0, 1)}
    write_text(out / "results.csv", to_csv(res["fits"]))
    for name in ("mcmc", "render", "throughput"):
        write_text(out / f"{name}.csv", to_csv(res[name]))
    write_text(out / "machine.json", json.dumps(res["machine"], indent=2) + "\n")
    plot_pareto(res["fits"], out / "pareto.png")
    plot_throughput(res["throughput"], out / "throughput.png")
    md = [f"# brdffit bench ({res['machine']['grid']})\n", "Machine: " + ", ".join(
        f"{k} {v}" for k, v in res["machine"].items()) + "\n",
        "## Fits (float64; times in s; errors relative)\n", to_markdown(res["fits"]),
        "## MCMC\n", to_markdown(res["mcmc"]), "## Renderer\n", to_markdown(res["render"]),
        "## Model throughput\n", to_markdown(res["throughput"]), "![pareto](pareto.png)\n",
        "![throughput](throughput.png)\n"]
    write_text(out / "results.md", "\n".join(md))
    return res


__all__ = ["BASELINE", "FIT_COLUMNS", "FULL", "Grid", "NUMPY_MODELS", "QUICK", "baseline_fit", "best_time",
           "elementwise_peak", "fit_grid", "machine", "mcmc_bench", "numpy_blinn_phong", "numpy_cook_torrance",
           "pareto_front", "render_bench", "run", "throughput_bench", "timeit", "to_csv", "to_markdown",
           "torus_mesh"]

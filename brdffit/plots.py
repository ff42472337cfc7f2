"""Plots of fits and posteriors: corner, trace, and in-plane slices with posterior bands.

matplotlib (Agg) and corner are imported inside the functions: ``import corner``
takes seconds, and the CLI should not pay for it unless it draws.  Every PNG is
written atomically (:func:`brdffit.atomic.atomic_path`).
"""

from __future__ import annotations

import json
import math
import os

import numpy as np

from .atomic import atomic_path
from .errors import BrdfError

KINDS = {"corner": "corner plot of the posterior (needs --mcmc)",
         "trace": "trace of every walker, burn-in marked (needs --mcmc)",
         "slices": "measured vs fitted in-plane slices, with 68% / 95% posterior bands when there is a chain"}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, out):
    with atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    _pyplot().close(fig)
    return str(out)


def load_fit(path) -> dict:
    try:
        with open(path, encoding="utf-8") as f:
            fit = json.load(f)
    except json.JSONDecodeError as e:
        raise BrdfError(f"{path}: not a fit file (invalid JSON: {e.msg}, line {e.lineno})") from None
    if not isinstance(fit, dict) or "model" not in fit or "x" not in fit:
        raise BrdfError(f"{path}: not a fit file (no 'model' and 'x'): write one with 'brdffit fit -o FIT.json'")
    return fit


def load_chain(fit: dict, fit_path=None) -> dict:
    """The saved chain of a fit, or a BrdfError saying how to make one."""
    path = fit.get("chain")
    if not path:
        raise BrdfError(f"{fit_path or 'the fit'}: no MCMC chain: run 'brdffit fit --mcmc -o FIT.json' first")
    if not os.path.isabs(path) and fit_path:
        cand = os.path.join(os.path.dirname(os.path.abspath(fit_path)), os.path.basename(path))
        path = path if os.path.exists(path) else cand
    if not os.path.exists(path):
        raise BrdfError(f"{fit_path or 'the fit'}: its chain file {path} is missing")
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def corner_plot(chain: dict, out, truths=None):
    import corner

    labels = [str(v) for v in chain["labels"]]
    fig = corner.corner(chain["flat"], labels=labels, truths=truths, quantiles=(0.16, 0.5, 0.84),
                        show_titles=True, title_fmt=".3g")
    return _save(fig, out)


def trace_plot(chain: dict, out):
    plt = _pyplot()
    c = chain["chain"]  # (steps, walkers, dim)
    labels = [str(v) for v in chain["labels"]]
    fig, axes = plt.subplots(len(labels), 1, figsize=(8, 1.6 * len(labels) + 0.6), sharex=True, squeeze=False)
    for i, ax in enumerate(axes[:, 0]):
        ax.plot(c[:, :, i], color="k", alpha=0.25, lw=0.6)
        ax.axvline(int(chain["burn_in"]), color="C3", lw=1)
        ax.set_ylabel(labels[i])
    axes[-1, 0].set_xlabel("step (red: end of burn-in)")
    fig.tight_layout()
    return _save(fig, out)


def _inplane(samples, tol=1e-3):
    """Rows whose directions lie in the plane of incidence, with the signed theta_o (+ on the specular side)."""
    wi, wo = samples.wi, samples.wo
    cross = wi[:, 0] * wo[:, 1] - wi[:, 1] * wo[:, 0]
    keep = np.abs(cross) < tol
    hi_ = np.hypot(wi[:, 0], wi[:, 1])
    ho = np.hypot(wo[:, 0], wo[:, 1])
    same = wi[:, 0] * wo[:, 0] + wi[:, 1] * wo[:, 1] > 0
    to = np.degrees(np.arccos(np.clip(wo[:, 2], -1, 1)))
    signed = np.where(same & (ho > 1e-9) & (hi_ > 1e-9), -to, to)
    ti = np.degrees(np.arccos(np.clip(wi[:, 2], -1, 1)))
    return keep, np.round(ti, 1), signed


def slices_plot(fit: dict, samples, out, chain: dict | None = None, draws=100, seed=0, max_slices=5):
    """Measured values and the fit along the in-plane slices, one panel per channel (up to 3)."""
    from . import mcmc
    from .samples import SampleSet

    plt = _pyplot()
    keep, ti, signed = _inplane(samples)
    if not keep.any():
        raise BrdfError("slices: the samples have no pairs in the plane of incidence")
    angles = np.unique(ti[keep])
    if len(angles) > max_slices:
        angles = angles[np.linspace(0, len(angles) - 1, max_slices).round().astype(int)]
    grid = np.linspace(-89.0, 89.0, 179)
    rows = []
    for a in angles:
        t = np.radians(a)
        wi = np.tile([math.sin(t), 0.0, math.cos(t)], (len(grid), 1))
        g = np.radians(grid)
        wo = np.stack([-np.sin(g), np.zeros_like(g), np.cos(g)], 1)  # + : specular side (phi_o = 180)
        rows.append((wi, wo))
    c = samples.n_channels
    dense = SampleSet(np.concatenate([r[0] for r in rows]), np.concatenate([r[1] for r in rows]),
                      np.zeros((len(grid) * len(angles), c)), channels=samples.channels)
    best = mcmc.predict_draws(fit["model"], np.asarray(fit["x"])[None], dense)[0]
    band = None
    if chain is not None:
        flat = chain["flat"]
        pick = np.random.default_rng(seed).choice(len(flat), size=min(draws, len(flat)), replace=False)
        pred = mcmc.predict_draws(fit["model"], flat[pick], dense)
        band = np.percentile(pred, [2.5, 16, 84, 97.5], axis=0)
    n_panels = min(c, 3)
    fig, axes = plt.subplots(1, n_panels, figsize=(5.5 * n_panels, 4), squeeze=False)
    for ch in range(n_panels):
        ax = axes[0, ch]
        for k, a in enumerate(angles):
            col = f"C{k}"
            sl = slice(k * len(grid), (k + 1) * len(grid))
            if band is not None:
                ax.fill_between(grid, band[0, sl, ch], band[3, sl, ch], color=col, alpha=0.15, lw=0)
                ax.fill_between(grid, band[1, sl, ch], band[2, sl, ch], color=col, alpha=0.3, lw=0)
            ax.plot(grid, best[sl, ch], color=col, lw=1.2, label=f"θi = {a:g}°")
            m = keep & (ti == a) & samples.mask[:, ch]
            err = None if samples.sigma is None else samples.sigma[m, ch]
            ax.errorbar(signed[m], samples.values[m, ch], yerr=err, fmt=".", ms=3, color=col, elinewidth=0.6)
        ax.set_yscale("symlog", linthresh=max(1e-3, float(np.nanpercentile(np.abs(samples.values), 5))))
        ax.set_xlabel("θo in the plane of incidence (°, + on the specular side)")
        ax.set_ylabel(f"BRDF (1/sr), {samples.channels[ch]}")
        ax.legend(fontsize=7)
    what = "68% / 95% posterior bands" if band is not None else "no chain: fit only"
    fig.suptitle(f"{fit['model']}: measured (points) vs fit (lines), {what}", fontsize=9)
    fig.tight_layout()
    return _save(fig, out)


def plot(fit_path, kind, out, samples_path=None, draws=100, seed=0):
    """Draw plot ``kind`` of the fit file ``fit_path`` to ``out``; returns the path written."""
    if kind not in KINDS:
        raise BrdfError(f"unknown plot kind '{kind}' (known: {', '.join(KINDS)})")
    fit = load_fit(fit_path)
    if kind == "corner":
        chain = load_chain(fit, fit_path)
        return corner_plot(chain, out, truths=list(chain["x_fit"]) + [1.0] * (len(chain["labels"]) - len(fit["x"])))
    if kind == "trace":
        return trace_plot(load_chain(fit, fit_path), out)
    from .io import load_samples

    src = samples_path or fit.get("source")
    if not src:
        raise BrdfError(f"{fit_path}: no 'source' sample file recorded: give --samples FILE")
    if not os.path.exists(src):
        raise BrdfError(f"{fit_path}: its sample file {src} is missing: give --samples FILE")
    chain = load_chain(fit, fit_path) if fit.get("chain") else None
    return slices_plot(fit, load_samples(src), out, chain, draws=draws, seed=seed)

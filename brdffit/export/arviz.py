"""ArviZ: a fit's MCMC posterior as ``arviz.InferenceData``, written as netCDF (``brdffit export --format arviz``).

Groups (Kumar et al. 2019, "ArviZ a unified library for exploratory analysis of Bayesian models in
Python", JOSS 4(33), 1143; the InferenceData schema):

``posterior``
    the chain after burn-in and thinning, one ArviZ *chain* per emcee walker: each model parameter as a
    variable (a ``channel`` dimension for colour parameters), and ``log_noise_scale`` where it was sampled;
``log_likelihood``
    ``y``: the log-density of each measured value under each draw (walkers x draws x values), the
    sampler's own likelihood (Gaussian or Student-t, sigma of the data or the fit's residual scale,
    times the sampled noise scale), normalised as a density of the value: ``arviz.loo`` works on it;
``sample_stats``
    ``lp``: the sampler's log-probability of each draw;
``observed_data``
    ``y``: the measured values (the fitted ones, sample-major then channel; masked values are left out).

The attributes hold the fit's metadata (model, channels, sample file, likelihood, burn-in, thin, and
the fit file's JSON under ``brdffit_fit``).  The R-hat and effective sample sizes that ``brdffit fit --mcmc``
prints are ArviZ's too, from its light array functions (``arviz_stats.base``, see :mod:`brdffit.mcmc`).
"""

from __future__ import annotations

import json
import math
import os
import warnings

import numpy as np

from ..atomic import atomic_path
from ..errors import BrdfError
from ..results import FitFile

#: at most this many log-likelihood values (draws x measured values) are written: draws are thinned further
MAX_VALUES = 20_000_000
NU = 4.0  # the Student-t likelihood's degrees of freedom (brdffit.mcmc.NU)


def import_arviz():
    """arviz, imported without its FutureWarning about the coming 1.0 refactor (pinned below 1.0 here)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        import arviz

    return arviz


def _samples(fitfile: FitFile, samples):
    from .. import io
    from ..samples import SampleSet

    if isinstance(samples, SampleSet):
        return samples
    src = os.fspath(samples) if samples is not None else fitfile.source
    if src is None:
        raise BrdfError(f"{fitfile.path or 'the fit'}: records no sample file: the log-likelihood needs the data "
                        "(give the sample file)")
    if not os.path.exists(src):
        raise BrdfError(f"{src}: the fit's sample file is missing: the log-likelihood needs the data")
    return io.load_samples(src)


def pointwise_log_likelihood(model, samples, thetas, x_fit, likelihood="gaussian", noise_scale=False):
    """log p(y_i | theta) of every fitted value (K, n_values) for K draws (the chain's columns), as the
    sampler's likelihood writes it (brdffit.mcmc), plus the terms that make it a density of y_i."""
    import jax
    import jax.numpy as jnp

    from ..fitting.problem import Spec, prepare_data, residuals
    from ..params import Layout

    spec = Spec(model, samples.n_channels, "wls")
    p = Layout(model, samples.n_channels).size
    d = prepare_data(samples, "wls")
    w = d["w"].ravel()
    keep = np.flatnonzero(d["m"].ravel() > 0)
    dj = {k: jnp.asarray(v) for k, v in d.items()}
    res = jax.jit(jax.vmap(lambda x: residuals(spec, x, dj)))
    n_used = keep.size
    if samples.sigma is not None:
        s0 = 1.0
    else:
        r = np.asarray(residuals(spec, jnp.asarray(x_fit, float), dj))
        s0 = math.sqrt(max(float(r @ r), 1e-300) / max(n_used - p, 1))
    thetas = np.asarray(thetas, float)
    out = []
    for k in range(0, len(thetas), 512):
        t = thetas[k:k + 512]
        z = np.asarray(res(jnp.asarray(t[:, :p])))[:, keep]
        s = s0 * (np.exp(t[:, p:p + 1]) if noise_scale else np.ones((len(t), 1)))
        z = z / s
        logw = np.log(w[keep])[None, :]
        if likelihood == "student":
            c = math.lgamma(0.5 * (NU + 1)) - math.lgamma(0.5 * NU) - 0.5 * math.log(NU * math.pi)
            out.append(c - np.log(s) + logw - 0.5 * (NU + 1) * np.log1p(z * z / NU))
        else:
            out.append(-0.5 * math.log(2 * math.pi) - np.log(s) + logw - 0.5 * z * z)
    return np.concatenate(out), keep


def inference_data(fitfile: FitFile, samples=None):
    """The fit's posterior as ``arviz.InferenceData`` (see the module's docstring)."""
    from .. import __version__
    from ..params import Layout

    az = import_arviz()
    chain = fitfile.chain()
    entry = fitfile.best
    mc = dict(fitfile.data.get("mcmc") or {})
    data = _samples(fitfile, samples)
    model, channels = entry.model, tuple(data.channels)
    layout = Layout(model, len(channels), channels)
    n_par = layout.size
    noise = chain.chain.shape[2] == n_par + 1
    if chain.chain.shape[2] not in (n_par, n_par + 1):
        raise BrdfError(f"{fitfile.chain_path}: the chain has {chain.chain.shape[2]} columns but '{model.name}' with "
                        f"{len(channels)} channels has {n_par} parameters: wrong sample file for this fit?")
    c = chain.get_chain(chain.burn_in, chain.thin)  # (S, W, D)
    n_obs = int(np.count_nonzero(data.mask))
    step = max(1, math.ceil(c.shape[0] * c.shape[1] * n_obs / MAX_VALUES))
    c = c[::step]
    lp = chain.get_log_prob(chain.burn_in, chain.thin)[::step]
    s, walkers, dim = c.shape
    flat = c.transpose(1, 0, 2).reshape(-1, dim)
    ll, keep = pointwise_log_likelihood(model, data, flat, chain.x_fit, mc.get("likelihood", "gaussian"), noise)
    posterior, dims, i = {}, {}, 0
    for spec_, n in zip(model.params, layout.sizes):
        block = c[:, :, i:i + n].transpose(1, 0, 2)  # (walker, draw, n)
        if spec_.per_channel and len(channels) > 1:
            posterior[spec_.name] = block
            dims[spec_.name] = ["channel"]
        else:
            posterior[spec_.name] = block[:, :, 0]
        i += n
    if noise:
        posterior[chain.labels[-1]] = c[:, :, -1].T
    rows, cols = np.unravel_index(keep, data.mask.shape)
    attrs = {"brdffit": __version__, "model": model.name, "channels": ",".join(channels),
             "source": str(fitfile.source or ""), "fit_file": str(fitfile.path or ""),
             "likelihood": str(mc.get("likelihood", "gaussian")), "noise_scale": int(noise),
             "burn_in": int(chain.burn_in), "thin": int(chain.thin * step), "walkers": int(walkers),
             "labels": ",".join(chain.labels),
             "brdffit_fit": json.dumps({k: v for k, v in fitfile.data.items() if k not in ("correlation",)},
                                       allow_nan=False)}
    return az.from_dict(
        posterior=posterior,
        log_likelihood={"y": ll.reshape(walkers, s, -1)},
        sample_stats={"lp": lp.T},
        observed_data={"y": data.values[rows, cols]},
        coords={"channel": list(channels), "value": np.arange(keep.size)},
        dims={**dims, "y": ["value"]},
        attrs=attrs,
    )


def write(fitfile: FitFile, out: str, samples=None):
    """Write :func:`inference_data` as netCDF to ``out`` (atomically); returns an ExportResult."""
    from . import ExportResult

    idata = inference_data(fitfile, samples)
    with atomic_path(out) as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # xarray's notices about its coming defaults
        idata.to_netcdf(str(tmp))
    meta = dict(idata.attrs) if hasattr(idata, "attrs") else {}
    entry = fitfile.best
    return ExportResult("arviz", out, (out,), entry.model.name, entry.model.name, dict(entry.params), True, None,
                        None, {k: v for k, v in meta.items() if k != "brdffit_fit"}, idata)


def read(path):
    """An InferenceData written by :func:`write`."""
    az = import_arviz()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        return az.from_netcdf(os.fspath(path))


__all__ = ["MAX_VALUES", "import_arviz", "inference_data", "pointwise_log_likelihood", "read",
           "write"]

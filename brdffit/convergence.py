"""R-hat and effective sample sizes of an MCMC chain: rank-normalised, split, bulk and tail.

Vehtari, Gelman, Simpson, Carpenter and Buerkner 2021, "Rank-normalization,
folding, and localization: an improved R-hat for assessing convergence of
MCMC", Bayesian Analysis 16(2), 667-718:

- split each chain in halves (eq. 4's chains are the halves); rank-normalise
  the pooled draws, z = Phi^-1((r - 3/8) / (S + 1/4)) (section 4.1, Blom's
  offset);
- R-hat (eq. 3 on the z-scores) is the larger of the bulk R-hat and the R-hat
  of the folded draws |x - median| (section 4.2);
- ESS (section 3.2, eqs. 10-11): S / tau with tau = -1 + 2 sum rho_t over
  Geyer's initial positive sequence of pair sums, made monotone; the
  autocovariance of each chain by FFT, pooled over chains as in eq. 10;
  bulk-ESS on the z-scores, tail-ESS the smaller ESS of the indicators
  x <= q05 and x <= q95 (section 4.3).

ArviZ computes the same quantities (the tests check it to 1e-9); brdffit
computes them itself because ``import arviz`` (xarray, pandas, matplotlib)
took 0.74 s of a cold ``brdffit fit --mcmc``, measured with ``-X importtime``.
Vectorised over parameters: one FFT for all columns.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import ndtri
from scipy.stats import rankdata


def _split(x: np.ndarray) -> np.ndarray:
    """(chains, draws, k) -> (2 chains, draws // 2, k); an odd middle draw is dropped."""
    half = x.shape[1] // 2
    return np.concatenate([x[:, :half], x[:, x.shape[1] - half:]], axis=0)


def _z(x: np.ndarray) -> np.ndarray:
    """Rank-normalised z-scores of each column's pooled draws (average ranks for ties)."""
    m, n, k = x.shape
    r = rankdata(x.reshape(m * n, k), axis=0, method="average")
    return ndtri((r - 0.375) / (m * n + 0.25)).reshape(m, n, k)


def _rhat(x: np.ndarray) -> np.ndarray:
    n = x.shape[1]
    within = x.var(axis=1, ddof=1).mean(axis=0)
    between = n * x.mean(axis=1).var(axis=0, ddof=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt((between / within + n - 1) / n)


def _ess(x: np.ndarray) -> np.ndarray:
    """ESS of each column of (chains, draws, k)."""
    m, n, k = x.shape
    c = x - x.mean(axis=1, keepdims=True)
    size = 1 << (2 * n - 1).bit_length()
    f = np.fft.rfft(c, n=size, axis=1)
    acov = np.fft.irfft(f * np.conjugate(f), n=size, axis=1)[:, :n] / n  # (m, n, k), biased
    mean_var = acov[:, 0].mean(axis=0) * n / (n - 1.0)
    var_plus = mean_var * (n - 1.0) / n
    if m > 1:
        var_plus = var_plus + x.mean(axis=1).var(axis=0, ddof=1)
    out = np.empty(k)
    flat = np.ptp(x.reshape(m * n, k), axis=0) < np.finfo(float).resolution
    with np.errstate(invalid="ignore", divide="ignore"):
        rho_all = 1.0 - (mean_var - acov.mean(axis=0)) / var_plus  # (n, k)
    for j in range(k):
        if flat[j]:
            out[j] = m * n  # a constant column: every draw is independent information
            continue
        out[j] = _ess_from_rho(rho_all[:, j], m * n)
    return out


def _ess_from_rho(rho: np.ndarray, total: int) -> float:
    """Geyer's initial positive then monotone sequence (eq. 11) on autocorrelations rho[0..n-1]."""
    n = len(rho)
    r = np.zeros(n)
    r[0], r[1] = 1.0, rho[1]
    even, odd = 1.0, rho[1]
    t = 1
    while t < n - 3 and even + odd > 0.0:
        even, odd = rho[t + 1], rho[t + 2]
        if even + odd >= 0:
            r[t + 1], r[t + 2] = even, odd
        t += 2
    last = t - 2
    if even > 0:
        r[last + 1] = even
    t = 1
    while t <= last - 2:
        if r[t + 1] + r[t + 2] > r[t - 1] + r[t]:
            r[t + 1] = r[t + 2] = (r[t - 1] + r[t]) / 2.0
        t += 2
    if np.isnan(r).any():
        return math.nan
    tau = -1.0 + 2.0 * r[: last + 1].sum() + r[last + 1: last + 2].sum()
    return total / max(tau, 1.0 / math.log10(total))


def diagnostics(chain: np.ndarray) -> dict:
    """``rhat``, ``ess_bulk``, ``ess_tail``: lists over the columns of a (steps, walkers, dim) chain, with one
    chain per walker (None where a value is not finite, e.g. R-hat of a constant column).  Walkers of one
    ensemble are not independent chains: R-hat near 1 is necessary, not sufficient."""
    x = np.asarray(chain, float).transpose(1, 0, 2)  # (chain, draw, dim) = (walker, step, dim)
    if x.shape[1] < 4:
        nan = [None] * x.shape[2]
        return {"rhat": nan, "ess_bulk": list(nan), "ess_tail": list(nan)}
    s = _split(x)
    folded = np.abs(x - np.median(x.reshape(-1, x.shape[2]), axis=0))
    rhat = np.maximum(_rhat(_z(s)), _rhat(_z(_split(folded))))
    bulk = _ess(_z(s))
    q05, q95 = np.quantile(x.reshape(-1, x.shape[2]), [0.05, 0.95], axis=0)
    tail = np.minimum(_ess(_split((x <= q05).astype(float))), _ess(_split((x <= q95).astype(float))))

    def clean(a):
        return [float(v) if math.isfinite(v) else None for v in a]

    return {"rhat": clean(rhat), "ess_bulk": clean(bulk), "ess_tail": clean(tail)}


__all__ = ["diagnostics"]

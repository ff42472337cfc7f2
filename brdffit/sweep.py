"""The default-fit sweep: random truths over the box real materials occupy, fitted with the defaults.

A default fit is *right* when it lands at the global optimum, judged the only
way that needs no second fitter: its chi-square (with the data's sigmas) is no
worse than that of the true parameters, which are a feasible point, within a
tolerance far below the noise (:data:`SLACK`).  A fit that is not right is a
*false minimum*; if it also says ``converged`` with no warning it is *silent*.

The regimes: roughness / alpha 0.01-0.9, exponents
5-5,000, eta 0.05-3 and k 0.5-8, kd 0-0.9, anisotropy ratios up to 10, noise
0.5-5%, geometries ``gonio``, ``inplane`` (isotropic models: the only ones it
identifies), ``hemisphere``, sparse hemisphere sets of 100-300 samples and
MERL-grid bins.  Used by ``tests/test_defaults.py`` and ``benchmarks/default_fit.py``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .models import Model, get_model, list_models
from .samples import SampleSet

#: models swept beyond the registry
SUMS = ("lambert+ggx", "ggx+ggx", "lambert+ggx_conductor")
GEOMETRIES = ("gonio", "inplane", "hemisphere", "sparse", "merl")
#: a fit is right when chi2_fit <= chi2_true + max(SLACK_ABS, SLACK_REL chi2_true): far below the noise,
#: whose chi-square scatters by sqrt(2 n)
SLACK_ABS, SLACK_REL = 2.0, 1e-3


def models() -> tuple[str, ...]:
    return tuple(list_models()) + SUMS


def _loguniform(rng, lo, hi):
    return float(np.exp(rng.uniform(math.log(lo), math.log(hi))))


def random_truth(model: Model | str, rng: np.random.Generator, n_channels: int = 3) -> dict:
    """Parameters drawn over the regime box, by each parameter's declared role."""
    model = get_model(model)
    out: dict = {}
    shared: dict[str, float] = {}
    for s in model.params:
        base = s.name.rsplit(".", 1)[-1]
        if s.per_channel:
            if s.role == "diffuse":
                v = rng.uniform(0.0, 0.9) * rng.uniform(0.5, 1.0, n_channels)
                v = np.where(rng.random() < 0.15, 0.0, v)  # some materials have no diffuse term at all
            elif s.role == "ior":
                v = rng.uniform(0.05, 3.0, n_channels) if base == "eta" else rng.uniform(0.5, 8.0, n_channels)
            elif s.upper > 10:  # a peak value in 1/sr (unnormalized Phong / Blinn-Phong)
                v = _loguniform(rng, 0.1, 50.0) * rng.uniform(0.5, 1.0, n_channels)
            else:  # f0, ks, rs
                v = _loguniform(rng, 0.02, 1.0) * rng.uniform(0.6, 1.0, n_channels)
            out[s.name] = np.clip(v, s.lower, s.upper).tolist()
        else:
            lobe = s.name.rsplit(".", 1)[0] if "." in s.name else ""
            if s.role == "metallic":  # most materials are a dielectric or a metal; a few blend the two
                u = rng.random()
                v = 0.0 if u < 0.4 else 1.0 if u < 0.8 else rng.uniform(0.0, 1.0)
            elif s.role == "roughness" and base in ("sigma",):
                v = rng.uniform(0.05, min(1.2, s.upper * 0.95))
            elif s.role in ("roughness", "exponent"):
                lo, hi = (0.01, 0.9) if s.role == "roughness" else (5.0, 5000.0)
                partner = shared.get(lobe + "/" + s.role)
                if partner is not None:  # the second axis of an anisotropic lobe: a ratio up to 10
                    v = float(np.clip(partner * _loguniform(rng, 0.1, 10.0), lo, hi))
                else:
                    v = _loguniform(rng, lo, hi)
                    shared[lobe + "/" + s.role] = v
            else:
                v = rng.uniform(s.lower, s.upper)
            out[s.name] = float(np.clip(v, s.lower, s.upper))
    return out


@dataclasses.dataclass(frozen=True)
class Case:
    model: str
    truth: dict
    geometry: str
    noise: float
    seed: int

    @property
    def name(self) -> str:
        return f"{self.model}/{self.geometry}/{self.seed}"


def cases(model: str, k: int, seed: int = 0, geometries=GEOMETRIES) -> list[Case]:
    """``k`` seeded cases of ``model``: random truths, geometries in turn (in-plane only for isotropic models)."""
    m = get_model(model)
    geos = [g for g in geometries if not (g == "inplane" and m.anisotropic)]
    rng = np.random.default_rng([seed, sum(map(ord, model))])
    out = []
    for i in range(k):
        truth = random_truth(m, rng)
        out.append(Case(model, truth, geos[i % len(geos)], float(_loguniform(rng, 0.005, 0.05)), seed * 1000 + i))
    return out


def make(case: Case, small: bool = True) -> SampleSet:
    """The case's samples (``small``: coarse grids, a few hundred samples, for the test suite)."""
    from . import synth

    noise = synth.Instrument(gain=case.noise, floor=1e-4)
    rng = np.random.default_rng(case.seed)
    g = case.geometry
    if g == "gonio":
        opts = dict(theta_o_step=10.0, phi_o_step=30.0) if small else {}
    elif g == "inplane":
        opts = dict(theta_o_step=5.0) if small else {}
    elif g == "hemisphere":
        opts = dict(n=500 if small else 2000)
    elif g == "sparse":
        g, opts = "hemisphere", dict(n=int(rng.integers(100, 301)))
    else:
        opts = dict(subsample=10 if small else 4, rotate=get_model(case.model).anisotropic)
    return synth.generate(case.model, case.truth, g, seed=case.seed, noise=noise, **opts)[0]


def chi2(model: str, samples: SampleSet, params: dict) -> float:
    """The default fit's objective at ``params``: r.r of (f - y) / sigma, times the solid-angle weights
    where the data carry them."""
    f = np.asarray(get_model(model).eval({k: np.asarray(v) for k, v in params.items()}, samples.wi, samples.wo))
    f = np.broadcast_to(f.reshape(samples.n, -1), samples.values.shape)
    r = np.where(samples.mask, (f - samples.values) / samples.sigma, 0.0)
    if samples.weights is not None:
        r = r * np.sqrt(samples.weights)[:, None]
    return float(np.sum(r * r))


def judge(case: Case, samples: SampleSet, result) -> dict:
    """Right, or a false minimum (and whether it said so)."""
    c_true = chi2(case.model, samples, case.truth)
    c_fit = chi2(case.model, samples, result.params) if np.all(np.isfinite(result.x)) else math.inf
    right = bool(math.isfinite(c_fit) and c_fit <= c_true + max(SLACK_ABS, SLACK_REL * c_true))
    flagged = (not result.converged) or bool(result.warnings)
    return {"case": case.name, "model": case.model, "geometry": case.geometry, "n": samples.n,
            "chi2_true": c_true, "chi2_fit": c_fit, "right": right, "flagged": flagged,
            "silent": (not right) and not flagged, "seconds": result.seconds}

"""Right by default: the default fit lands at the global optimum, for every model, over the regimes of real
materials (brdffit.sweep), and says so when it cannot."""

import math

import numpy as np
import pytest

from brdffit import fitting, sweep, synth
from brdffit.fitting import solvers
from brdffit.samples import SampleSet

MODELS = sweep.models()


@pytest.fixture(autouse=True)
def _forget_compiled():
    yield
    solvers.clear()  # each model compiles its own solvers: keep the process's compiled code bounded


@pytest.mark.parametrize("model", MODELS)
def test_default_fit_finds_the_global_optimum(model):
    """10 seeded random truths per model, the sweep's geometries in turn, 0.5-5% noise: no false minimum."""
    wrong = []
    for case in sweep.cases(model, 10):
        s = sweep.make(case, small=True)
        r = fitting.fit(s, model)
        v = sweep.judge(case, s, r)
        if not v["right"]:
            wrong.append(f"{case.name}: chi2 {v['chi2_fit']:.6g} > truth's {v['chi2_true']:.6g}"
                         f"{' (silent)' if v['silent'] else ''}")
        else:
            assert r.converged, (case.name, r.warnings, r.message)
    assert not wrong, wrong


@pytest.mark.slow
@pytest.mark.parametrize("model", MODELS)
def test_default_fit_finds_the_global_optimum_full_size(model):
    """The same on full-size data (2,454-sample gonio scans, 2,000-sample hemispheres, finer MERL grids), 20 truths."""
    wrong = []
    for case in sweep.cases(model, 20, seed=1):
        s = sweep.make(case, small=False)
        v = sweep.judge(case, s, fitting.fit(s, model))
        if not v["right"]:
            wrong.append(f"{case.name}: chi2 {v['chi2_fit']:.6g} > truth's {v['chi2_true']:.6g}")
    assert not wrong, wrong


def test_two_lobes_on_sparse_data_reach_the_optimum_or_say_so():
    """A case of the full-size sweep that ended silently wrong (reduced chi-square 3.9 reported as converged,
    every candidate of the scan in a wrong basin): the escalation's space-filling starts find the optimum,
    and a fit that explains the data no better is never called converged."""
    case = next(c for c in sweep.cases("ggx+ggx", 20, seed=1) if c.name == "ggx+ggx/sparse/1010")
    s = sweep.make(case, small=False)
    v = sweep.judge(case, s, fitting.fit(s, "ggx+ggx"))
    assert v["right"], v
    # the false minimum the default fit reported as converged before (a solve from it stays there)
    trap = {"ggx.kd": [0.487, 0.503, 0.432], "ggx.f0": [0.334, 0.318, 0.302], "ggx.alpha_x": 0.504,
            "ggx.alpha_y": 0.799, "ggx2.f0": [0.0, 0.0, 0.0], "ggx2.alpha_x": 0.158, "ggx2.alpha_y": 0.0217}
    wrong = fitting.fit(s, "ggx+ggx", x0=trap)
    assert sweep.judge(case, s, wrong)["chi2_fit"] > 2 * v["chi2_true"]
    assert not wrong.converged and any("does not explain the data" in w for w in wrong.warnings)


def _separable_ggx_conductor(wi, wo, alpha, eta, k):
    """Mitsuba's and pbrt's rough conductor, written here from the formulas: isotropic GGX D, the *separable*
    Smith masking G1(wi) G1(wo) (not brdffit's height-correlated G2), the exact conductor Fresnel of eta + i k."""
    h = wi + wo
    h = h / np.linalg.norm(h, axis=1, keepdims=True)
    ci, co, ch = wi[:, 2], wo[:, 2], h[:, 2]
    a2 = alpha * alpha
    d = a2 / (math.pi * (ch * ch * (a2 - 1.0) + 1.0) ** 2)

    def g1(c):
        tan2 = (1.0 - c * c) / (c * c)
        return 2.0 / (1.0 + np.sqrt(1.0 + a2 * tan2))

    cos = np.sum(h * wo, axis=1)[:, None]
    n2 = eta**2 - k**2 - (1.0 - cos**2)
    a2pb2 = np.sqrt(n2**2 + 4.0 * eta**2 * k**2)
    a = np.sqrt(0.5 * (a2pb2 + n2))
    rs = (a2pb2 + cos**2 - 2 * a * cos) / (a2pb2 + cos**2 + 2 * a * cos)
    rp = rs * (cos**2 * a2pb2 + (1 - cos**2) ** 2 - 2 * a * cos * (1 - cos**2)) / (
        cos**2 * a2pb2 + (1 - cos**2) ** 2 + 2 * a * cos * (1 - cos**2))
    f = 0.5 * (rs + rp)
    return (d * g1(ci) * g1(co) / (4.0 * ci * co))[:, None] * f


def test_conductor_data_of_another_renderer_is_fitted_to_its_optimum():
    """Data made as Mitsuba's roughconductor makes them (alpha 0.2, gold-like eta and k, 2,000 gonio pairs, 1%
    noise): brdffit's ggx_conductor differs in its G term, yet the default fit must reach the optimum of that
    model, which 64 starts find, and the lobe width must come out near 0.2 (not the false 0.0003)."""
    rng = np.random.default_rng(3)
    wi, wo = synth.gonio(theta_i_step=15.0, theta_o_step=5.0, phi_o_step=15.0)
    keep = rng.choice(len(wi), 2000, replace=False)
    wi, wo = wi[keep], wo[keep]
    eta, k = np.array([0.18, 0.42, 1.37]), np.array([3.42, 2.35, 1.77])
    f = _separable_ggx_conductor(wi, wo, 0.2, eta, k)
    sigma = 0.01 * f + 1e-4
    s = SampleSet(wi, wo, f + sigma * rng.standard_normal(f.shape), sigma=sigma, channels=("r", "g", "b"))
    r = fitting.fit(s, "ggx_conductor")
    many = fitting.fit(s, "ggx_conductor", starts=64)
    chi2 = sweep.chi2("ggx_conductor", s, r.params)
    best = min(chi2, sweep.chi2("ggx_conductor", s, many.params))
    assert chi2 <= best * (1 + 1e-6) + 1e-6, (chi2, best, r.params)
    assert r.params["alpha_x"] == pytest.approx(0.2, rel=0.1) and r.params["alpha_y"] == pytest.approx(0.2, rel=0.1)
    assert min(r.params["k"]) > 0.5  # not on the bound k = 0 of the false minimum


def test_a_false_minimum_is_never_silent():
    """From a start in the wrong basin (x0 turns the search off) the solver stops at a local minimum: the data's
    sigmas show it, and the result says so."""
    truth = {"kd": 0.2, "f0": 0.9, "alpha_x": 0.02, "alpha_y": 0.02}
    s, _ = synth.generate("ggx", truth, "hemisphere", seed=0, n=300, noise=synth.Instrument(gain=0.01, floor=1e-4))
    r = fitting.fit(s, "ggx", x0={"alpha_x": 1.0, "alpha_y": 1.0})
    right = fitting.fit(s, "ggx")
    assert right.converged and not right.warnings
    assert r.loss > 10 * right.loss
    assert not r.converged and any("does not explain the data" in w for w in r.warnings)


def test_not_finite_is_not_converged():
    """One value of 1e300 (a corrupt reading): the loss is not finite, and the fit must not say converged."""
    s, _ = synth.generate("lambert", {"albedo": 0.5}, "hemisphere", seed=0, n=200,
                          noise=synth.Instrument(gain=0.01, floor=1e-3))
    values = s.values.copy()
    values[3] = 1e300
    r = fitting.fit(SampleSet(s.wi, s.wo, values, sigma=s.sigma), "lambert")
    assert not r.converged and any("not finite" in w for w in r.warnings)


def test_a_model_that_cannot_explain_the_data_starts_only_from_the_basins_its_scan_saw(monkeypatch):
    """cook_torrance (one shape parameter, colours projected: the scan is the exact profile of the cost) on the
    anisotropic GGX data of brushed_metal, which it cannot explain: the escalation starts from the scan's other
    local minima only, not from six more candidates and space-filling starts (10 starts before), and ends at the
    same cost as all of those, saying that the data are not explained."""
    import os

    from brdffit import io
    from brdffit.fitting import search

    s = io.load_samples(os.path.join(os.path.dirname(os.path.dirname(__file__)), "data_synthetic",
                                     "brushed_metal.csv"))
    r = fitting.fit(s, "cook_torrance")
    monkeypatch.setattr(search, "PROFILE_DIMS", ())
    every = fitting.fit(s, "cook_torrance")
    assert len(every.start_costs) >= 9
    assert max(1, len(r.start_costs)) <= 3
    assert r.loss <= every.loss * (1 + 1e-9)
    assert not r.converged and any("does not explain the data" in w for w in r.warnings)

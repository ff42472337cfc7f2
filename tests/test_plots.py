"""What the plots draw: axes, labels, lines, truth lines at the right values, slices that hold data."""

import numpy as np
import pytest

import brdffit
from brdffit import mcmc, plots, synth
from brdffit.errors import BrdfError
from brdffit.results import Chain, material

NOISE = synth.Instrument(gain=0.02, floor=0.002)


def _chain(x_fit, noise=True, steps=60, walkers=6, burn=10):
    rng = np.random.default_rng(0)
    labels = ["albedo", "sigma"] + ([mcmc.LOG_NOISE] if noise else [])
    centre = list(x_fit) + ([0.05] if noise else [])
    c = np.asarray(centre) + 0.01 * rng.standard_normal((steps, walkers, len(centre)))
    return Chain(c, -np.ones((steps, walkers)), labels, x_fit, burn, 2)


def test_corner_marks_the_optimum_and_log_noise_scale_at_zero():
    """The noise column holds log s: its truth line is at log 1 = 0, and its axis says log (issue #15's bug)."""
    chain = _chain([0.5, 0.3])
    truths = plots.corner_truths(chain)
    assert truths == [0.5, 0.3, 0.0]
    fig = plots.corner_figure(chain, truths)
    axes = np.array(fig.axes).reshape(3, 3)
    # the diagonal histograms carry a vertical truth line at each column's value
    for k, want in enumerate(truths):
        xs = [line.get_xdata()[0] for line in axes[k, k].get_lines() if len(set(line.get_xdata())) == 1]
        assert any(abs(x - want) < 1e-12 for x in xs), (k, xs)
    assert axes[2, 0].get_ylabel() == mcmc.LOG_NOISE and axes[2, 2].get_xlabel() == mcmc.LOG_NOISE
    assert axes[2, 0].get_xlabel() == "albedo"


def test_trace_has_a_panel_per_parameter_a_line_per_walker_and_the_burn_in():
    chain = _chain([0.5, 0.3], noise=False, walkers=6, burn=10)
    fig = plots.trace_figure(chain)
    assert len(fig.axes) == 2
    for ax, label in zip(fig.axes, chain.labels):
        assert ax.get_ylabel() == label
        lines = ax.get_lines()
        walkers = [ln for ln in lines if len(ln.get_xdata()) == 60]
        burn = [ln for ln in lines if len(set(ln.get_xdata())) == 1]
        assert len(walkers) == 6 and len(burn) == 1 and burn[0].get_xdata()[0] == 10


def test_slices_draw_the_fit_and_the_measured_points_of_each_incidence():
    s, truth = synth.generate("oren_nayar", {"albedo": [0.5, 0.4, 0.3], "sigma": 0.4}, "inplane", seed=0,
                              noise=NOISE, theta_i_step=30.0, theta_o_step=5.0)
    fit = material("oren_nayar", truth["params"], s.channels)
    fig = plots.slices_figure(fit, s)
    assert len(fig.axes) == 3
    angles = [0.0, 30.0, 60.0]
    for ax, ch in zip(fig.axes, s.channels):
        assert ax.get_ylabel() == f"BRDF (1/sr), {ch}" and "plane of incidence" in ax.get_xlabel()
        curves = [ln for ln in ax.get_lines() if len(ln.get_xdata()) == 179]
        assert len(curves) == len(angles)
        assert [ln.get_label() for ln in curves] == [f"θi = {a:g}°" for a in angles]
        # the curve at normal incidence is the model itself
        mid = curves[0].get_ydata()[89]  # theta_o = 0
        albedo = truth["params"]["albedo"][list(s.channels).index(ch)]
        want = float(brdffit.get_model("oren_nayar").eval({"albedo": albedo, "sigma": 0.4}, [0, 0, 1], [0, 0, 1]))
        assert mid == pytest.approx(want, rel=1e-9)
        points = sum(len(ln.get_xdata()) for ln in ax.get_lines() if ln.get_marker() == ".")
        assert points == s.n  # every sample of the in-plane scan is drawn, once
        labels = [t.get_text() for t in ax.get_yticklabels() if t.get_text()]
        assert len(labels) >= 3, labels  # a symlog axis with labelled decades


def test_slices_leave_out_incidences_without_data():
    """A MERL grid's in-plane bins include masked and below-horizon ones: no slice is drawn for those."""
    s, truth = synth.generate("ggx", {"kd": 0.1, "f0": 0.5, "alpha_x": 0.2, "alpha_y": 0.2}, "merl", seed=0,
                              noise=NOISE, subsample=9)
    angles, keep, ti, _ = plots.slice_angles(s)
    assert np.all(angles < 90)
    for a in angles:
        assert np.any(keep & (ti == a))


def test_slices_refuse_a_fit_of_other_channels():
    s, _ = synth.generate("lambert", {"albedo": 0.5}, "inplane", seed=0, noise=NOISE)
    with pytest.raises(BrdfError, match="wrong sample file"):
        plots.slices_figure(material("lambert", {"albedo": [0.5, 0.4, 0.3]}), s)

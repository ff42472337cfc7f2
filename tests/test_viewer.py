"""The notebook viewer, driven from its controls without a browser."""

import asyncio
import json
import os
import subprocess
import sys

import numpy as np
import pytest

import brdffit
from brdffit.render import read_exr

pytest.importorskip("ipywidgets")

from brdffit.viewer import Viewer, viewer  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SIZE = (96, 80)
FIT = {"model": "cook_torrance", "params": {"kd": [0.6, 0.2, 0.1], "f0": [0.04, 0.04, 0.04], "roughness": 0.3},
       "channels": ["r", "g", "b"],
       "fits": [{"model": "cook_torrance", "params": {"kd": [0.6, 0.2, 0.1], "f0": [0.04, 0.04, 0.04],
                                                       "roughness": 0.3}},
                {"model": "lambert", "params": {"albedo": [0.5, 0.3, 0.2]}}]}


@pytest.fixture(scope="module")
def v():
    return viewer(FIT, "sphere", size=SIZE, plot=False)


def _index(view, label):
    return [e.label for e in view.entries].index(label)


def test_both_spellings_are_callable():
    import brdffit.viewer as mod

    assert callable(brdffit.viewer) and callable(mod) and mod.viewer is viewer


def test_every_fitted_model_and_parameter_has_a_control(v):
    labels = [e.label for e in v.entries]
    assert labels[:2] == ["cook_torrance", "lambert"] and "ggx (defaults)" in labels
    assert set(v.params) == {"kd[r]", "kd[g]", "kd[b]", "f0[r]", "f0[g]", "f0[b]", "roughness"}
    r = v.params["roughness"]
    assert 10 ** r.min >= 1e-4 - 1e-12 and 10 ** r.max <= 1.0 + 1e-12 and r.value == pytest.approx(0.3)


def test_brighter_light_gives_a_proportionally_brighter_image(v):
    v.controls["ambient"].value = 0.0
    v.controls["light.intensity"].value = 30.0
    a = v.flush().rgb.copy()
    g = v.renderer.geometry_passes
    v.controls["light.intensity"].value = 90.0
    b = v.flush().rgb
    assert a.max() > 0.05
    np.testing.assert_allclose(b, 3.0 * a, rtol=1e-5, atol=1e-7)
    assert v.renderer.geometry_passes == g  # a light change is a lighting pass only


def test_model_switch_reuses_the_gbuffer_and_compiles_nothing(v):
    ct, lam = _index(v, "cook_torrance"), _index(v, "lambert")
    ggx = _index(v, "ggx (defaults)")  # anisotropic: reads tangents, which needs="all" already holds
    for k in (ct, lam, ggx):  # first use of each model compiles its lighting kernel once
        v.controls["model"].value = k
        v.flush()
    g, c, n = v.renderer.geometry_passes, v.renderer.compiles, v.renderer.lighting_passes
    frames = {}
    for k in (ct, lam, ggx, lam, ct):
        v.controls["model"].value = k
        frames[k] = v.flush().rgb
    v.params["kd[r]"].value = 0.9
    v.flush()
    assert v.renderer.geometry_passes == g and v.renderer.compiles == c
    assert v.renderer.lighting_passes == n + 6
    assert not np.allclose(frames[ct], frames[lam])
    assert set(v.params) == {"kd[r]", "kd[g]", "kd[b]", "f0[r]", "f0[g]", "f0[b]", "roughness"}


def test_only_camera_and_object_changes_run_the_geometry_pass(v):
    v.flush(force=True)
    g = v.renderer.geometry_passes
    v.controls["camera.yaw"].value = 25.0
    v.flush()
    assert v.renderer.geometry_passes == g + 1
    v.controls["rotate.y"].value = 40.0
    v.flush()
    assert v.renderer.geometry_passes == g + 2
    for name, value in (("exposure", 1.0), ("ambient", 0.1), ("light.colour", "#ff8000"), ("light.z", 4.0)):
        v.controls[name].value = value
        v.flush()
    assert v.renderer.geometry_passes == g + 2


def test_changes_are_coalesced_into_one_frame(v):
    v.controls["model"].value = _index(v, "cook_torrance")
    v.flush(force=True)
    n = v.renderer.lighting_passes
    for x in np.linspace(0.1, 0.9, 9):  # a dragged slider: nothing renders until the flush
        v.params["roughness"].value = float(x)
    assert v.renderer.lighting_passes == n
    v.flush()
    v.flush()  # nothing pending: no frame
    assert v.renderer.lighting_passes == n + 1
    assert v.entry().params["roughness"] == pytest.approx(0.9)


def test_in_an_event_loop_a_burst_of_changes_renders_once(v):
    async def drag():
        n = v.flushes
        for x in np.linspace(20.0, 60.0, 12):
            v.controls["light.intensity"].value = float(x)
        assert v.flushes == n
        await asyncio.sleep(v.coalesce_s + 0.2)
        return v.flushes - n

    assert asyncio.run(drag()) == 1
    assert v.view().light.intensity == pytest.approx(60.0)


def test_in_an_event_loop_the_plot_follows_the_image():
    w = viewer("cook_torrance", size=(32, 32))
    w.flush()
    before, events = w.plot_image.value, []
    w.image.observe(lambda _c: events.append("image"), names="value")
    w.plot_image.observe(lambda _c: events.append("plot"), names="value")

    async def drag():
        w.params["roughness"].value = 0.11
        await asyncio.sleep(w.coalesce_s + 0.5)

    asyncio.run(drag())
    assert events == ["image", "plot"] and w.plot_image.value != before and "plot" in w.timings


def test_difference_of_a_model_with_itself_is_black(v):
    v.controls["model"].value = _index(v, "lambert")
    v.controls["compare"].value = _index(v, "lambert")
    v.controls["difference"].value = True
    v.flush()
    assert v.other_frame is not None and v.other_image.value[:4] == b"\x89PNG"
    from PIL import Image
    import io

    assert np.asarray(Image.open(io.BytesIO(v.other_image.value))).max() == 0
    v.controls["compare"].value = -1
    v.flush()
    assert v.other_image.layout.display == "none"


def test_saved_fit_renders_to_the_same_pixels_through_the_cli(tmp_path):
    v = viewer(FIT, "sphere", size=SIZE, plot=False)
    c = v.controls
    c["model"].value = _index(v, "cook_torrance")
    v.params["kd[g]"].value = 0.45
    v.params["roughness"].value = 0.17
    c["light.kind"].value = "directional"
    c["light.x"].value, c["light.y"].value, c["light.z"].value = 0.7, 0.9, 1.3
    c["light.colour"].value = "#ffd0a0"
    c["light.intensity"].value = 2.5
    c["ambient"].value = 0.05
    c["camera.yaw"].value, c["camera.pitch"].value, c["camera.distance"].value = 30.0, 15.0, 4.2
    c["position.x"].value, c["scale"].value, c["rotate.z"].value = 0.2, 0.8, 33.0
    c["exposure"].value = 0.5
    png, exr, fit = v.save(tmp_path / "view")
    with open(fit) as fh:
        saved = json.load(fh)
    assert saved["model"] == "cook_torrance" and saved["params"]["roughness"] == 0.17
    assert saved["params"]["kd"][1] == 0.45 and saved["channels"] == ["r", "g", "b"]
    args = saved["view"]["cli"][2:]
    out_png, out_exr = tmp_path / "cli.png", tmp_path / "cli.exr"
    args[args.index("-o") + 1], args[args.index("--exr") + 1] = str(out_png), str(out_exr)
    res = subprocess.run([sys.executable, "-m", "brdffit.cli.main", "render", *args], capture_output=True, text=True,
                         cwd=REPO, timeout=300)
    assert res.returncode == 0, res.stderr
    from PIL import Image

    np.testing.assert_array_equal(np.asarray(Image.open(out_png)), np.asarray(Image.open(png)))
    np.testing.assert_array_equal(read_exr(out_exr), read_exr(exr))
    assert np.asarray(Image.open(png)).max() > 0


def test_measured_points_and_slice_plot(tmp_path):
    src = os.path.join(REPO, "data_synthetic", "red_plastic.csv")
    with open(os.path.join(REPO, "data_synthetic", "red_plastic.truth.json")) as fh:
        truth = json.load(fh)
    v = viewer({"model": truth["model"], "params": truth["params"], "source": src}, size=(32, 32))
    x, vals = v.measured_slice(v.controls["slice.theta_i"].value)
    assert len(x) > 3 and vals.shape[1] == 3
    xc, f = v.slice_curve(v.entry(), v.controls["slice.theta_i"].value)
    assert f.shape == (len(xc), 3) and np.all(np.isfinite(f)) and f.max() > 0
    v.flush()
    assert v.plot_image.value[:4] == b"\x89PNG" and "plot" in v.timings
    v.controls["exposure"].value = 1.0
    v.flush()
    assert "plot" not in v.timings  # the slice does not depend on exposure: not redrawn
    assert v.fit_json()["source"] == src


def test_posterior_draws_replace_the_parameters(tmp_path):
    from brdffit.results import Chain

    chain = tmp_path / "chain.npz"
    flat = np.array([[0.2, 0.3, 0.4, 0.05, 0.05, 0.05, 0.5], [0.3, 0.3, 0.3, 0.1, 0.1, 0.1, 0.25]])
    labels = brdffit.Layout(brdffit.get_model("cook_torrance"), 3).labels
    Chain(flat[:, None, :], np.zeros((2, 1)), labels, flat[0], 0, 1).save(chain)
    v = viewer({**FIT, "chain": str(chain)}, size=(32, 32), plot=False)
    s = v.controls["sample"]
    assert s.max == 2
    s.value = 2
    assert v.entry().params["roughness"] == 0.25 and v.params["roughness"].value == pytest.approx(0.25)
    s.value = 0
    assert v.entry().params["roughness"] == 0.3


def test_bad_input_is_one_clear_error():
    with pytest.raises(brdffit.BrdfError, match="cannot show"):
        Viewer(42)
    with pytest.raises(brdffit.BrdfError, match="object"):
        viewer("lambert", brdffit.render.Scene(), size=(16, 16), plot=False).cli_args("f.json", "o.png")

"""The synthetic gonioreflectometer: geometries, noise statistics, determinism, the CLI, data_synthetic/."""

import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from brdffit import io as bio
from brdffit import synth
from brdffit.errors import BrdfError
from brdffit.models import get_model
from brdffit.params import Layout, broadcast_channels

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = ROOT / "data_synthetic"


def _truth_values(samples, truth):
    m = get_model(truth["model"])
    p = broadcast_channels(m, {k: np.asarray(v) for k, v in truth["params"].items()}, samples.n_channels)
    return np.asarray(m.eval(p, samples.wi, samples.wo)).reshape(samples.n, samples.n_channels)


# --- geometries -----------------------------------------------------------------------
def test_inplane_geometry():
    wi, wo = synth.inplane(theta_i_step=30, theta_i_max=60, theta_o_step=10, theta_o_max=80)
    assert len(wi) == 3 * 17
    np.testing.assert_allclose(wi[:, 1], 0, atol=1e-15)
    np.testing.assert_allclose(wo[:, 1], 0, atol=1e-15)  # phi_o is 0 or 180: in the plane
    assert np.isclose(np.degrees(np.arccos(wo[:, 2])).max(), 80)


def test_gonio_geometry_counts():
    wi, wo = synth.gonio(theta_i_step=30, theta_i_max=60, phi_i_step=90, theta_o_step=10, theta_o_max=80,
                         phi_o_step=30)
    detector = 1 + 8 * 12
    assert len(wi) == (1 + 2 * 4) * detector  # theta_i 0 once, 30 and 60 at four rotations
    assert len(np.unique(np.round(wo, 12), axis=0)) == detector


def test_hemisphere_is_uniform_in_solid_angle():
    wi, wo = synth.hemisphere(np.random.default_rng(0), n=20000)
    assert (wi[:, 2] > 0).all() and (wo[:, 2] > 0).all()
    np.testing.assert_allclose(np.linalg.norm(wo, axis=1), 1, rtol=1e-14)
    assert abs(wi[:, 2].mean() - 0.5) < 0.01 and abs(wo[:, 0].mean()) < 0.01  # cos(theta) uniform


def test_merl_geometry_and_weights():
    s, truth = synth.generate("lambert", ["albedo=0.5"], "merl", 0, subsample=10)
    assert (s.wi[:, 2] > 0).all() and (s.wo[:, 2] > 0).all()
    idx = bio.merl_index(s.wi, s.wo)
    i, j, k = np.unravel_index(idx, bio.MERL_SHAPE)
    assert (i % 10 == 0).all() and (j % 10 == 0).all() and (k % 10 == 0).all()
    np.testing.assert_array_equal(s.weights, bio.merl_weights()[idx])
    r, _ = synth.generate("lambert", [], "merl", 0, subsample=10, rotate=True)
    assert (bio.merl_index(r.wi, r.wo) == idx).all() and np.ptp(np.arctan2(r.wi[:, 1], r.wi[:, 0])) > 3


# --- channels, parameters, errors ---------------------------------------------------------
def test_channels_from_parameters():
    s, t = synth.generate("lambert", ["albedo=0.8,0.1,0.1"], "inplane", 0)
    assert s.channels == ("r", "g", "b") and t["params"]["albedo"] == [0.8, 0.1, 0.1]
    np.testing.assert_allclose(s.values[0], np.array([0.8, 0.1, 0.1]) / math.pi)
    assert synth.generate("lambert", [], "inplane", 0)[0].channels == ("value",)
    assert synth.generate("lambert", ["albedo=0.1,0.2"], "inplane", 0)[0].channels == ("c0", "c1")
    s, t = synth.generate("lambert", ["albedo=0.5"], "inplane", 0, channels=["450nm", "550nm"])
    assert s.channels == ("450nm", "550nm") and t["params"]["albedo"] == [0.5, 0.5]


@pytest.mark.parametrize("call, match", [
    (lambda: synth.generate("lambert", ["albedo=2"], "inplane"), "outside its bounds"),
    (lambda: synth.generate("lambert", [], "spiral"), "unknown geometry 'spiral'"),
    (lambda: synth.generate("lambert", [], "inplane", phi_o_step=5), "takes no option 'phi_o_step'"),
    (lambda: synth.generate("lambert", [], "gonio", theta_o_max=95), "theta_o_max = 95"),
    (lambda: synth.generate("lambert", ["albedo=0.1,0.2"], "inplane", channels=["r", "g", "b"]), "2 values for 3"),
    (lambda: synth.generate("lambert", [], "inplane", channels=["theta_i"]), "channel names"),
    (lambda: synth.generate("lambert", [], "inplane", 0, synth.Instrument(jitter=0.1)), "sigma 0"),
    (lambda: synth.Instrument(gain=-1), "gain = -1"),
    (lambda: synth.Instrument(outliers=1.0), "outliers = 1.0"),
])
def test_generate_errors(call, match):
    with pytest.raises(BrdfError, match=match):
        call()


# --- the noise model ------------------------------------------------------------------------
def test_noise_residuals_over_sigma_are_standard_normal(tmp_path):
    noise = synth.Instrument(gain=0.05, floor=0.01, shot=0.002)
    s, truth = synth.generate("cook_torrance", ["kd=0.6,0.2,0.05", "roughness=0.4"], "hemisphere", 7, noise, n=4000)
    z = (s.values - _truth_values(s, truth)) / s.sigma
    assert abs(z.std() - 1) < 0.03 and abs(z.mean()) < 0.03
    # each term matters: without the shot term the spread would be well above 1
    part = np.sqrt((0.05 * _truth_values(s, truth)) ** 2 + 0.01**2)
    assert ((s.values - _truth_values(s, truth)) / part).std() > 1.1
    # and the CSV keeps it (9 digits)
    p = tmp_path / "n.csv"
    synth.write_generated(p, s, truth)
    with pytest.warns(bio.NegativeValuesWarning, match=r"n\.csv: \d+ negative values"):  # the floor's noise
        back = bio.read_csv(p)
    z = (back.values - _truth_values(back, truth)) / back.sigma
    assert abs(z.std() - 1) < 0.03


def test_jitter_is_propagated_into_sigma():
    noise = synth.Instrument(jitter=0.3, floor=1e-4)
    s, truth = synth.generate("ggx", ["kd=0.1", "alpha_x=0.25", "alpha_y=0.35"], "gonio", 3, noise)
    z = (s.values - _truth_values(s, truth)) / s.sigma
    assert abs(z.std() - 1) < 0.1
    assert s.sigma.max() > 100 * noise.floor  # the jitter term dominates on the lobe's flanks


def test_outliers_saturation_and_blind_cone():
    noise = synth.Instrument(gain=0.01, outliers=0.05, saturation=2.0, blind_cone=5.0)
    s, truth = synth.generate("blinn_phong", ["kd=0.2", "ks=4", "exponent=100"], "inplane", 1, noise,
                              theta_o_step=1)
    fx = truth["effects"]
    assert fx["blind_cone_removed"] > 0
    assert (np.degrees(np.arccos(np.sum(s.wi * s.wo, axis=1))) >= 5 - 1e-9).all()
    assert len(fx["outlier_rows"]) == round(0.05 * (s.n))
    z = np.abs(s.values - _truth_values(s, truth))[:, 0] / s.sigma[:, 0]
    rows = np.array(fx["outlier_rows"])
    clean = np.setdiff1d(np.arange(s.n), np.concatenate([rows, fx["saturated_rows"]]).astype(int))
    assert (z[rows] > 5).mean() > 0.9 and (z[clean] < 5).all()
    assert fx["saturated_rows"] and s.values.max() == 2.0
    assert truth["n_samples"] == s.n and truth["noise"]["saturation"] == 2.0


def test_same_seed_same_samples_other_seed_not():
    noise = synth.Instrument(gain=0.02, floor=1e-3, jitter=0.1, outliers=0.01)
    a, ta = synth.generate("ggx", [], "hemisphere", 11, noise, n=300)
    b, tb = synth.generate("ggx", [], "hemisphere", 11, noise, n=300)
    c, _ = synth.generate("ggx", [], "hemisphere", 12, noise, n=300)
    assert ta == tb and (a.values == b.values).all() and (a.wi == b.wi).all()
    assert not np.allclose(a.values, c.values)


# --- the CLI ------------------------------------------------------------------------------------
def _cli(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "brdffit.cli.main", "generate", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=120)


def test_cli_same_seed_same_bytes(tmp_path):
    """The command writes exactly what the library writes for the same seed: bytes depend on nothing else."""
    params = ["lambert.albedo=0.5,0.3,0.2", "ggx.alpha_x=0.2"]
    args = ["--model", "lambert+ggx", "-p", params[0], "-p", params[1], "--geometry", "gonio",
            "--theta-o-step", "10", "--phi-o-step", "30", "--seed", "3", "--gain", "0.02", "--floor", "0.001",
            "--jitter", "0.1", "-o", str(tmp_path / "a.csv")]
    r = _cli(*args)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("wrote 582 samples x 3 channels")
    samples, truth = synth.generate("lambert+ggx", params, "gonio", 3,
                                    synth.Instrument(gain=0.02, floor=0.001, jitter=0.1),
                                    theta_o_step=10.0, phi_o_step=30.0)
    synth.write_generated(tmp_path / "b.csv", samples, truth)
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
    assert (tmp_path / "a.truth.json").read_bytes() == (tmp_path / "b.truth.json").read_bytes()
    truth = json.loads((tmp_path / "a.truth.json").read_text())
    assert truth["seed"] == 3 and truth["geometry"]["theta_o_step"] == 10.0 and truth["noise"]["jitter"] == 0.1
    assert truth["params"]["lambert.albedo"] == [0.5, 0.3, 0.2] and truth["version"]
    s = bio.read_csv(tmp_path / "a.csv")
    assert s.channels == ("r", "g", "b") and s.sigma is not None and s.n == truth["n_samples"]


@pytest.mark.parametrize("args, part", [
    (["--model", "lambert", "-p", "albedo=1.5"], "albedo' = 1.5 is outside its bounds"),
    (["--model", "lambert", "--geometry", "inplane", "--phi-o-step", "5"], "takes no option 'phi_o_step'"),
    (["--model", "lambert", "--seed", "x"], "invalid int value: 'x'"),
])
def test_cli_errors_are_one_line_and_write_nothing(tmp_path, args, part):
    out = tmp_path / "out.csv"
    r = _cli(*args, "-o", str(out))
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and part in r.stderr and "Traceback" not in r.stderr
    assert list(tmp_path.iterdir()) == []


def test_cli_missing_output_folder(tmp_path):
    r = _cli("--model", "lambert", "-o", str(tmp_path / "nope" / "x.csv"))
    assert r.returncode == 2 and "does not exist" in r.stderr and r.stderr.count("\n") == 1


# --- data_synthetic/ ---------------------------------------------------------------------------
def _make():
    spec = importlib.util.spec_from_file_location("make_synthetic", SHIPPED / "make.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


MAKE = _make()
NAMES = [m["name"] for m in MAKE.MATERIALS]


def test_shipped_materials_are_small():
    sizes = [(SHIPPED / f"{n}.csv").stat().st_size for n in NAMES]
    assert max(sizes) < 1_000_000 and sum(sizes) < 4_000_000
    assert (SHIPPED / "README.md").read_text() == MAKE.readme()


@pytest.mark.parametrize("name", NAMES)
def test_shipped_material_regenerates_byte_for_byte(tmp_path, name):
    m = next(m for m in MAKE.MATERIALS if m["name"] == name)
    samples, truth = MAKE.build(m)
    synth.write_generated(tmp_path / f"{name}.csv", samples, truth)
    for f in (f"{name}.csv", f"{name}.truth.json"):
        assert (tmp_path / f).read_bytes() == (SHIPPED / f).read_bytes(), f


@pytest.mark.parametrize("name", NAMES)
def test_shipped_material_is_identifiable(name):
    """The Fisher information of the file's own samples pins every parameter to a few percent."""
    s = bio.read_csv(SHIPPED / f"{name}.csv")
    truth = json.loads((SHIPPED / f"{name}.truth.json").read_text())
    m = get_model(truth["model"])
    layout = Layout(m, s.n_channels, s.channels)
    x = layout.flatten({k: np.asarray(v) for k, v in truth["params"].items()})

    def scaled(x):
        return (np.asarray(m.eval(layout.unflatten(x), s.wi, s.wo)).reshape(s.n, s.n_channels) / s.sigma).ravel()

    steps = 1e-6 * np.maximum(np.abs(x), 1e-3)
    j = np.column_stack([(scaled(x + h) - scaled(x - h)) / (2 * h[k]) for k, h in enumerate(np.diag(steps))])
    se = np.sqrt(np.diag(np.linalg.inv(j.T @ j)))
    assert (se / np.abs(x)).max() < 0.05
    z = (s.values - _truth_values(s, truth)) / s.sigma
    assert abs(z.std() - 1) < 0.1  # its noise is what its sigma says

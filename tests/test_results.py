"""The fit file: one writer, one reader that validates, strict JSON, chains beside it."""

import json
import math
import os

import numpy as np
import pytest

from brdffit import fitting, results, synth
from brdffit.errors import BrdfError, FitFileError
from brdffit.results import Chain, load_fit, save_fit

NOISE = synth.Instrument(gain=0.02, floor=1e-3)


@pytest.fixture(scope="module")
def fitted():
    s, _ = synth.generate("cook_torrance", {"kd": [0.5, 0.3, 0.2], "f0": 0.04, "roughness": 0.4}, "hemisphere",
                          seed=0, noise=NOISE, n=400)
    return s, fitting.fit(s, "cook_torrance"), fitting.fit(s, "lambert")


def _strict_loads(text):
    def refuse(token):
        raise ValueError(f"non-standard JSON token {token}")

    return json.loads(text, parse_constant=refuse)


def test_round_trip(tmp_path, fitted):
    s, ct, lam = fitted
    path = tmp_path / "fit.json"
    assert save_fit(path, [ct, lam], source=tmp_path / "s.csv") == []
    data = _strict_loads(path.read_text())
    assert data["format"] == results.FORMAT and data["best"] == "cook_torrance" and len(data["fits"]) == 2
    ff = load_fit(path)
    assert ff.best.model.name == "cook_torrance" and [e.model.name for e in ff.entries] == ["cook_torrance", "lambert"]
    np.testing.assert_allclose(ff.best.x, ct.x, rtol=1e-15)
    assert ff.best.channels == ("r", "g", "b") and ff.source == str(tmp_path / "s.csv")
    assert ff.chain_path is None
    with pytest.raises(FitFileError, match="no MCMC chain"):
        ff.chain()


def test_chain_lives_beside_the_fit_and_moves_with_it(tmp_path, fitted):
    s, ct, _ = fitted
    steps, walkers = 20, 8
    rng = np.random.default_rng(0)
    chain = Chain(ct.x + 1e-3 * rng.standard_normal((steps, walkers, len(ct.x))), rng.random((steps, walkers)),
                  ct.labels, ct.x, 5, 2)
    post = results.Posterior({"roughness": {"mean": 0.4}}, {"walkers": walkers, "steps": steps}, chain)
    a = tmp_path / "a"
    a.mkdir()
    save_fit(a / "fit.json", ct, posterior=post)
    data = json.loads((a / "fit.json").read_text())
    assert data["chain"] == "fit.chain.npz"  # relative: the folder can move
    b = tmp_path / "moved"
    os.rename(a, b)
    again = load_fit(b / "fit.json").chain()
    np.testing.assert_array_equal(again.get_chain(), chain.get_chain())
    assert again.labels == ct.labels and again.burn_in == 5 and again.thin == 2
    assert again.flat.shape == ((steps - 5 + 1) // 2 * walkers, len(ct.x))


def test_non_finite_numbers_are_written_as_null_with_a_warning(tmp_path, fitted):
    import dataclasses

    _, ct, _ = fitted
    bad = dataclasses.replace(ct, rmse=math.inf, loss=math.nan, converged=False)
    warns = save_fit(tmp_path / "fit.json", bad)
    data = _strict_loads((tmp_path / "fit.json").read_text())
    assert data["rmse"] is None and data["loss"] is None and data["converged"] is False
    assert len(warns) == 1 and "rmse" in warns[0] and "null" in warns[0]


@pytest.mark.parametrize("edit, needle", [
    (lambda d: d.pop("params"), "no 'params'"),
    (lambda d: d["params"].pop("roughness"), "roughness of 'cook_torrance' missing"),
    (lambda d: d.update(model="glass"), "unknown model 'glass'"),
    (lambda d: d["params"].update(roughness=7.0), "outside its bounds"),
    (lambda d: d["params"].update(roughness="rough"), "expected a number"),
    (lambda d: d["params"].update(kd=[0.1, 0.2]), "2 values for 3 channels"),
    (lambda d: d.update(x=d["x"][:3]), "'x' must be a list of 7 numbers"),
    (lambda d: d.update(x=["a"] * 7), "'x' must be a list of 7 numbers"),
    (lambda d: d["x"].__setitem__(0, float("nan")), "not finite"),
    (lambda d: d["x"].__setitem__(0, 0.9), "'x' and 'params' disagree"),
    (lambda d: d.update(channels="rgb"), "'channels' must be a non-empty list"),
])
def test_the_reader_refuses_what_it_cannot_trust(tmp_path, fitted, edit, needle):
    _, ct, _ = fitted
    doc, _ = results.fit_document(ct)
    edit(doc)
    path = tmp_path / "fit.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(FitFileError, match=needle) as e:
        load_fit(path)
    assert "\n" not in str(e.value) and str(path) in str(e.value)


def test_a_chain_that_is_not_one_is_one_line(tmp_path):
    bad = tmp_path / "c.npz"
    bad.write_bytes(b"not a zip file")
    with pytest.raises(FitFileError, match="not a chain file") as e:
        Chain.load(bad)
    assert "\n" not in str(e.value)
    np.savez(tmp_path / "other.npz", something=np.zeros(3))
    with pytest.raises(FitFileError, match="not a brdffit chain file"):
        Chain.load(tmp_path / "other.npz")


def test_fit_results_are_frozen(fitted):
    _, ct, _ = fitted
    with pytest.raises(Exception):
        ct.loss = 0.0
    with pytest.raises(ValueError):
        ct.x[0] = 1.0
    assert isinstance(ct.warnings, tuple) and isinstance(ct.at_bound, tuple)


def test_one_writer_of_parameters(fitted):
    """Fit files, truth files and the viewer all write parameters with params_to_json."""
    import inspect

    from brdffit import synth as synth_mod
    from brdffit import viewer

    for mod in (synth_mod, viewer, results):
        assert "params_to_json" in inspect.getsource(mod)
    with pytest.raises(BrdfError):
        results.material("lambert", {"albedo": [0.1, 0.2]}, ("r", "g", "b"))

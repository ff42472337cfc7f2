"""`brdffit bench --quick` as CI runs it, the baseline's fairness, and `brdffit stress`."""

import csv
import math

import numpy as np
import pytest
from conftest import random_dirs, run_cli

import brdffit
from brdffit import bench, stress


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    r = run_cli("bench", "--quick", "--no-progress", "-o", out, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return out


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def filled(rows, columns=None):
    assert rows
    if columns is not None:
        assert tuple(rows[0]) == tuple(columns)
    for row in rows:
        for k, v in row.items():
            assert v not in ("", None), (k, row)
            try:
                assert math.isfinite(float(v)), (k, row)
            except ValueError:
                pass  # a name, not a number


def test_quick_bench_writes_every_column_and_the_plots(quick):
    rows = read_csv(quick / "results.csv")
    filled(rows, bench.FIT_COLUMNS)
    methods = {r["method"] for r in rows}
    assert bench.BASELINE in methods and len(methods) >= 3
    for name in ("mcmc", "render", "throughput"):
        filled(read_csv(quick / f"{name}.csv"))
    for png in ("pareto.png", "throughput.png"):
        assert (quick / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (quick / "results.md").read_text()
    assert "| scipy+numpy (baseline) |" in md and "jax" in md
    assert not list(quick.glob(".*.tmp*")), "a temporary file was left behind"


def test_baseline_agrees_with_ours_on_easy_data(quick):
    rows = read_csv(quick / "results.csv")
    easy = min(float(r["noise"]) for r in rows)
    for r in rows:
        if float(r["noise"]) == easy:
            assert float(r["param_err"]) < 0.05, r
            assert float(r["diff_vs_baseline"]) < 1e-4, r  # the same optimum: the comparison is fair
            assert r["converged"] == "True", r


@pytest.mark.parametrize("name", list(bench.NUMPY_MODELS))
def test_numpy_baseline_models_are_the_same_formula(name, rng):
    fn, truth = bench.NUMPY_MODELS[name]
    m = brdffit.get_model(name)
    wi, wo = random_dirs(rng, 500), random_dirs(rng, 500)
    x = stress.truth_vector(name, 3, truth)
    want = np.asarray(m.eval(brdffit.Layout(m, 3).unflatten(x), wi, wo))
    np.testing.assert_allclose(fn(x, wi, wo), want, rtol=1e-12, atol=1e-300)


def test_pareto_front_keeps_only_undominated_points():
    t = [1.0, 2.0, 3.0, 0.5, 2.0]
    e = [1.0, 0.5, 0.6, 2.0, 0.5]
    assert bench.pareto_front(t, e).tolist() == [True, True, False, True, True]


def test_stress_cli_counts_zero(tmp_path):
    r = run_cli("stress", "--no-fits", "-m", "cook_torrance", "-m", "ggx+ggx", "-o", tmp_path / "s.json")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "0 non-finite, 0 negative" in r.stdout
    assert (tmp_path / "s.json").exists()


def test_stress_checks_its_models_first_and_fits_only_theirs(monkeypatch, capsys):
    """``stress -m nosuch`` started its progress bar before the unknown name was refused (the error came after
    it, not as one line), and ``-m blinn_phong`` ("only this model") ran the hard fits of every model."""
    from brdffit.errors import BrdfError

    with pytest.raises(BrdfError, match="unknown model 'nosuch'"):
        stress.run(["nosuch"], progress=True)
    assert capsys.readouterr().err == ""
    seen = []
    monkeypatch.setattr(stress, "nonfinite_counts", lambda names, progress=False: [])
    monkeypatch.setattr(stress, "run_fit_case", lambda case: seen.append(case.model) or {"verdict": "right"})
    stress.run(["blinn_phong"])
    assert seen == ["blinn_phong", "blinn_phong"]  # its bad start, by each optimizer
    seen.clear()
    stress.run()
    assert set(seen) == {"cook_torrance", "ggx", "ward", "blinn_phong"}


def test_stress_grid_covers_bounds_and_directions():
    wi, wo = stress.stress_directions()
    assert np.allclose(np.linalg.norm(wi, axis=1), 1) and (wi[:, 2] < 0).any() and (wo[:, 2] < 0).any()
    assert any(np.allclose(a, b) for a, b in zip(wi, wo))
    m = brdffit.get_model("ggx")
    sets = stress.extreme_param_sets(m)
    for s in m.params:
        assert {s.lower, s.upper} <= {p[s.name] for p in sets}


CASES = stress.fit_cases()


@pytest.mark.parametrize("case", [
    pytest.param(c, id=c.name, marks=[pytest.mark.xfail(
        strict=True, reason="silently wrong today: needs a warning in fitting.py (chi2/dof >> 1, or a "
                            "non-identifiable parameter on a bound)")] if c.name in stress.KNOWN_SILENT else [])
    for c in CASES])
def test_hard_fit_is_right_or_flagged(case):
    r = stress.run_fit_case(case)
    assert np.isfinite(r["param_err"])
    assert r["verdict"] in ("right", "flagged"), r

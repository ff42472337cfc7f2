"""Fitting engine: recovery of known truth, bounds, multi-start, gradients, backends, batch, CLI."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import ROOT, run_cli

import brdffit
from brdffit import fitting, io, synth
from brdffit.errors import BrdfError

DATA = os.path.join(ROOT, "data_synthetic")
MATERIALS = sorted(f[:-11] for f in os.listdir(DATA) if f.endswith(".truth.json"))


def truth_of(name):
    with open(os.path.join(DATA, name + ".truth.json")) as f:
        return json.load(f)


def flat_truth(model, params, n_channels):
    layout = brdffit.Layout(brdffit.get_model(model), n_channels)
    return layout.flatten({k: np.broadcast_to(np.asarray(v, float), (n_channels,)) if isinstance(v, list) else v
                           for k, v in params.items()})


@pytest.mark.parametrize("name", MATERIALS)
def test_recovers_bundled_material_within_uncertainty(name):
    t = truth_of(name)
    s = io.load_samples(os.path.join(DATA, name + ".csv"))
    r = fitting.fit(s, t["model"])
    assert r.converged, r.message
    want = flat_truth(t["model"], t["params"], s.n_channels)
    sd = np.array([np.nan if v is None else v for v in _flat(r.stderr)])
    z = np.abs(r.x - want) / sd
    assert np.all(z < 5), dict(zip(r.labels, z))
    assert 0.7 < r.loss < 1.4  # reduced chi-square of a correct model with correct sigmas


def _flat(d):
    out = []
    for k in d:
        v = d[k]
        out += v if isinstance(v, list) else [v]
    return out


@pytest.mark.parametrize("name", MATERIALS)
def test_recovers_noise_free_truth_tightly(name):
    t = truth_of(name)
    g = dict(t["geometry"])
    geometry = g.pop("name")
    s, _ = synth.generate(t["model"], t["params"], geometry, seed=t["seed"], **g)
    r = fitting.fit(s, t["model"])
    want = flat_truth(t["model"], t["params"], s.n_channels)
    np.testing.assert_allclose(r.x, want, rtol=2e-5, atol=1e-7)


def _synthetic(model, params, n=600, noise=0.0, seed=0, geometry="hemisphere", floor=0.0):
    inst = synth.Instrument(gain=noise, floor=floor) if noise or floor else None
    s, _ = synth.generate(model, params, geometry, seed=seed, noise=inst, n=n)
    return s


@pytest.mark.parametrize("optimizer", ["varpro", "lm", "optimistix-lm"])
def test_optimum_on_a_bound_in_few_steps(optimizer):
    s = _synthetic("cook_torrance", {"kd": 0.0, "f0": 0.5, "roughness": 0.4})
    r = fitting.fit(s, "cook_torrance", optimizer=optimizer)
    assert r.params["kd"] == pytest.approx(0.0, abs=1e-6)
    assert r.params["roughness"] == pytest.approx(0.4, rel=1e-5)
    assert "kd" in r.at_bound and r.to_json()["stderr"]["kd"] is None
    # our solvers project onto the box: a few steps.  The sine transform that optimistix needs makes the
    # cost quadratic in u at the bound, so it approaches it linearly (measured: ~200 steps to 1e-8) ...
    assert r.iterations <= (30 if optimizer in ("varpro", "lm") else 200), r.iterations
    if optimizer.startswith("optimistix"):
        # ... but within a few tens of steps it is as close as any measurement can tell
        few = fitting.fit(s, "cook_torrance", optimizer=optimizer, max_steps=40)
        assert few.params["kd"] < 1e-4 and few.params["roughness"] == pytest.approx(0.4, rel=1e-5)


def test_multistart_finds_what_a_single_start_misses():
    """A sharp GGX lobe seen by 300 random samples: the single data-driven start of earlier versions falls
    into a false minimum; a multi-start, and the default search, find the truth."""
    truth = {"kd": 0.5, "f0": 0.5, "alpha_x": 0.15, "alpha_y": 0.3}
    s = synth.generate("ggx", truth, "hemisphere", seed=1, n=300)[0]
    single = fitting.fit(s, "ggx", search_mode="guess")
    multi = fitting.fit(s, "ggx", starts=16, seed=0, search_mode="guess")
    default = fitting.fit(s, "ggx")
    assert single.loss > 1e-3  # stuck: noise-free data, yet a large residual
    assert multi.loss < 1e-20 and default.loss < 1e-20
    np.testing.assert_allclose(multi.x, flat_truth("ggx", truth, 1), rtol=1e-6)
    np.testing.assert_allclose(default.x, flat_truth("ggx", truth, 1), rtol=1e-6)
    assert len(multi.start_costs) == 16


@pytest.mark.parametrize("loss", list(fitting.LOSSES))
def test_loss_gradient_matches_finite_differences(loss):
    s = _synthetic("ggx", {"kd": 0.2, "f0": 0.3, "alpha_x": 0.2, "alpha_y": 0.4}, n=300, noise=0.05)
    spec = fitting.Spec(brdffit.get_model("ggx"), 1, loss)
    d = {k: jnp.asarray(v) for k, v in fitting.prepare_data(s, loss, loss_scale=0.5).items()}

    def cost(x):
        r = fitting.residuals(spec, x, d)
        return 0.5 * r @ r

    x = jnp.array([0.25, 0.35, 0.25, 0.3])
    g = np.asarray(jax.grad(cost)(x))
    h = 1e-6
    fd = np.array([(cost(x.at[i].add(h)) - cost(x.at[i].add(-h))) / (2 * h) for i in range(4)])
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-8 * np.abs(fd).max())


ALL_BACKENDS = [o for o in fitting.OPTIMIZERS if o != "auto"]


@pytest.mark.parametrize("optimizer", ALL_BACKENDS)
def test_every_backend_recovers_easy_truth(optimizer):
    truth = {"kd": [0.5, 0.3], "f0": [0.05, 0.1], "roughness": 0.35}
    s = _synthetic("cook_torrance", truth, n=300)
    r = fitting.fit(s, "cook_torrance", optimizer=optimizer, max_steps=200)
    assert r.optimizer == optimizer
    np.testing.assert_allclose(r.x, flat_truth("cook_torrance", truth, 2), rtol=2e-3, atol=2e-4)
    for key in ("model", "params", "stderr", "loss", "rmse", "n_samples", "optimizer", "seconds", "converged"):
        assert key in r.to_json()


def test_uncertainty_without_sigma_is_scaled_by_reduced_chi_square():
    s = _synthetic("lambert+ggx", {"lambert.albedo": 0.4, "ggx.f0": 0.5, "ggx.alpha_x": 0.3, "ggx.alpha_y": 0.3},
                   n=2000, floor=0.01, seed=5)
    with_sigma = fitting.fit(s, "lambert+ggx")
    without = fitting.fit(brdffit.SampleSet(s.wi, s.wo, s.values), "lambert+ggx")
    for k in ("lambert.albedo", "ggx.alpha_x"):
        assert without.stderr[k] == pytest.approx(with_sigma.stderr[k], rel=0.25)
    # the stderr is honest: repeated noisy data sets scatter by about that much
    xs = [fitting.fit(_synthetic("lambert+ggx", {"lambert.albedo": 0.4, "ggx.f0": 0.5, "ggx.alpha_x": 0.3,
                                                 "ggx.alpha_y": 0.3}, n=2000, floor=0.01, seed=10 + i),
                      "lambert+ggx").params["ggx.alpha_x"] for i in range(12)]
    assert np.std(xs, ddof=1) == pytest.approx(with_sigma.stderr["ggx.alpha_x"], rel=0.6)


def test_warns_when_anisotropy_is_not_identifiable_in_plane():
    """In the plane of incidence h.y = 0: Ward's lobe sees alpha_y only through ks / alpha_y."""
    s, _ = synth.generate("ward", {"kd": 0.1, "ks": 0.5, "alpha_x": 0.2, "alpha_y": 0.3}, "inplane", seed=0,
                          noise=synth.Instrument(gain=0.01))
    r = fitting.fit(s, "ward")
    assert any("alpha_y" in w and "ks" in w and "not identifiable" in w for w in r.warnings), r.warnings
    full, _ = synth.generate("ward", {"kd": 0.1, "ks": 0.5, "alpha_x": 0.2, "alpha_y": 0.3}, "gonio", seed=0,
                             noise=synth.Instrument(gain=0.01))
    assert not fitting.fit(full, "ward").warnings


def test_batch_matches_single_fits():
    sets = [_synthetic("ggx", {"kd": 0.1 * i, "f0": 0.4, "alpha_x": 0.1 + 0.1 * i, "alpha_y": 0.3}, n=300 + 50 * i,
                       noise=0.02, seed=i) for i in range(3)]
    batch = fitting.fit_batch(sets, "ggx", progress=False)
    for s, b in zip(sets, batch):
        single = fitting.fit(s, "ggx")
        np.testing.assert_allclose(b.x, single.x, rtol=1e-5, atol=1e-7)


def test_batch_scan_rows_and_grid_are_each_sets_own():
    """A chunk's scan rows and grid are chosen for all sets at once (vectorized): they must be exactly what one
    set alone gets, also beyond the scan's row cap (where rows are chosen) and with masked values."""
    from brdffit.fitting import search as S
    from brdffit.fitting.problem import Spec, bucket, prepare_data, prepare_stack

    sets = [_synthetic("ggx", {"kd": [0.1 + 0.2 * i, 0.3, 0.5], "f0": [0.4, 0.3, 0.2], "alpha_x": 0.05 + 0.2 * i,
                               "alpha_y": 0.2}, n=1500, noise=0.02, seed=i) for i in range(3)]
    import dataclasses

    mask = np.ones(sets[1].values.shape, bool)
    mask[::7, 1] = False
    sets[1] = dataclasses.replace(sets[1], mask=mask)
    spec = Spec(brdffit.get_model("ggx"), 3, "wls")
    datas = [prepare_data(s, "wls", bucket(1500)) for s in sets]
    stacked = prepare_stack(sets, "wls", bucket(1500))
    rows = S.scan_rows(stacked)
    cands, unit, idx = S.grid_base(spec, rows, 0)
    totals = np.random.default_rng(0).uniform(1.0, 2.0, cands.shape[:2])  # costs with several local minima
    ranked = S.rank_grids(cands, unit, totals, spec, idx)
    for i, d in enumerate(datas):
        for k, v in d.items():
            np.testing.assert_array_equal(stacked[k][i], v)
        own = S.scan_rows(d)
        assert own["y"].shape[0] == S.SCAN_ROWS
        # the definition: the PEAK_ROWS brightest, then an even stride through the others (a mask and nonzero)
        bright = np.where(d["m"] > 0, d["y"], -np.inf).max(axis=1)
        peak = np.argpartition(-bright, S.PEAK_ROWS)[:S.PEAK_ROWS]
        others = np.setdiff1d(np.arange(len(bright)), peak)
        want = np.sort(np.concatenate([peak, others[np.linspace(0, len(others) - 1, S.SCAN_ROWS - S.PEAK_ROWS)
                                                           .astype(int)]]))
        np.testing.assert_array_equal(own["y"], d["y"][want])
        for k, v in own.items():
            np.testing.assert_array_equal(rows[k][i], v)
        c1, u1, i1 = S.grid_base(spec, own, 0)
        np.testing.assert_array_equal(cands[i], c1)
        np.testing.assert_array_equal(unit, u1)
        for a, b in zip(ranked[i], S.rank_grid(c1, u1, totals[i], spec, i1)):
            np.testing.assert_array_equal(a, b)
    batch = fitting.fit_batch(sets, "ggx", progress=False)
    for s, b in zip(sets, batch):
        np.testing.assert_allclose(b.x, fitting.fit(s, "ggx").x, rtol=1e-5, atol=1e-7)


def test_batch_threads_split_a_chunk_without_changing_results(monkeypatch):
    """A chunk's compiled calls run as equal slices in threads side by side: the same numbers as one call."""
    from brdffit.fitting import batch as B

    sets = [_synthetic("cook_torrance", {"kd": 0.1 + 0.1 * i, "f0": 0.05, "roughness": 0.2 + 0.1 * i}, n=300,
                       noise=0.01, seed=i) for i in range(4)]
    monkeypatch.setenv("BRDFFIT_THREADS", "1")
    assert B.threads() == 1
    one = fitting.fit_batch(sets, "cook_torrance", progress=False)
    monkeypatch.setenv("BRDFFIT_THREADS", "2")
    two = fitting.fit_batch(sets, "cook_torrance", progress=False)
    for a, b in zip(one, two):
        np.testing.assert_array_equal(a.x, b.x)
        np.testing.assert_array_equal(a.cov, b.cov)
        assert a.converged and b.converged and a.warnings == b.warnings


def test_prepared_data_go_to_the_device_without_a_copy():
    """prepare_stack's arrays start on 64-byte boundaries, where JAX's CPU client uses numpy's memory as it is
    (numpy's own allocations are 16-byte aligned: every fit's data were copied to the device)."""
    import jax

    from brdffit.fitting.problem import ALIGN, bucket, prepare_data, prepare_stack

    for n in (300, 700, 1500, 2500, 5000):
        s = _synthetic("cook_torrance", {"kd": 0.2, "f0": 0.05, "roughness": 0.3}, n=n)
        for d in (prepare_data(s, "wls"), prepare_stack([s, s, s], "wls", bucket(n))):
            for k, v in d.items():
                if k != "scale":
                    assert v.ctypes.data % ALIGN == 0, (n, k)
            if jax.default_backend() == "cpu":
                assert jax.device_put(d["y"]).unsafe_buffer_pointer() == d["y"].ctypes.data, n


def test_a_chunks_padding_is_skipped_and_shared_by_its_parts(monkeypatch):
    """A chunk padded to its compiled size: the padding sets are skipped by the compiled calls (zeros out, the
    live sets' numbers unchanged), the parts share them (5 sets in 2 parts of 3: 3 + 2 live), and the results
    are the single fits', a conductor's (its surrogate's batch padded too) as well."""
    import jax

    from brdffit.fitting import batch as B
    from brdffit.fitting.problem import Spec, prepare_stack
    from brdffit.fitting.solvers import mapped_fn, summary_fn

    sets = [_synthetic("cook_torrance", {"kd": 0.1 + 0.1 * i, "f0": 0.05, "roughness": 0.2 + 0.1 * i}, n=300,
                       noise=0.01, seed=i) for i in range(5)]
    spec = Spec(brdffit.get_model("cook_torrance"), sets[0].n_channels, "wls")
    stacked = prepare_stack(sets[:2], "wls", 512)
    xs = np.stack([fitting.fit(s, "cook_torrance").x for s in sets[:2]])
    has_sigma = np.ones(2, bool)
    out = mapped_fn(summary_fn, spec, "summary")(np.array([True, False]), xs, jax.device_put(stacked), has_sigma)
    one = summary_fn(spec)(xs[0], {k: v[0] for k, v in stacked.items()}, np.asarray(True))
    for k, v in out.items():
        np.testing.assert_allclose(np.asarray(v)[0], np.asarray(one[k]), rtol=1e-12, atol=1e-300)
        assert not np.any(np.asarray(v)[1]), k
    seen = []
    monkeypatch.setenv("BRDFFIT_THREADS", "2")
    real = B._fit_parts

    def spy(prepare, fit_part, group, size, k):
        seen.append((len(group), size, k))
        return real(prepare, lambda g, p, n: (seen.append((len(g), n)), fit_part(g, p, n))[1], group, size, k)

    monkeypatch.setattr(B, "_fit_parts", spy)
    batch = fitting.fit_batch(sets, "cook_torrance", progress=False)
    assert seen == [(5, 6, 2), (3, 3), (3, 2)], seen
    for s, b in zip(sets, batch):
        single = fitting.fit(s, "cook_torrance")
        np.testing.assert_allclose(b.x, single.x, rtol=1e-9, atol=1e-12)
        assert b.converged == single.converged and b.warnings == single.warnings
    metals = [_synthetic("ggx_conductor", {"kd": 0.02, "eta": [0.2, 0.9, 1.1], "k": [3.9, 2.4, 2.2],
                                            "alpha_x": 0.2 + 0.1 * i, "alpha_y": 0.3},
                         n=300, noise=0.01, seed=i) for i in range(3)]
    for s, b in zip(metals, fitting.fit_batch(metals, "ggx_conductor", progress=False)):
        np.testing.assert_allclose(b.x, fitting.fit(s, "ggx_conductor").x, rtol=1e-6, atol=1e-9)


def test_a_batch_keeps_freed_memory_for_reuse_unless_told_not_to():
    """fit_batch sets glibc's mmap and trim thresholds once (resources.reuse_freed_memory: chunk after chunk
    of the same large temporaries were mapped, zeroed and unmapped again); BRDFFIT_MALLOC=0 leaves malloc as it
    is.  Each in a fresh process: the setting is the process's."""
    code = ("import ctypes.util, sys; from brdffit import resources; ok = resources.reuse_freed_memory(); "
            "assert resources.reuse_freed_memory() is ok; print(ok, 'glibc' if 'libc.so.6' in "
            "(ctypes.util.find_library('c') or '') else 'other')")
    env = {**os.environ, "BRDFFIT_MALLOC": "0"}
    off = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert off.stdout.split()[0] == "False"
    env.pop("BRDFFIT_MALLOC")
    on = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    ok, libc = on.stdout.split()
    assert ok == ("True" if libc == "glibc" else "False"), on.stdout


def test_batch_chunks_are_few_shapes_with_little_padding():
    from brdffit.fitting.batch import GRAIN, _chunk_size

    sizes = set()
    for n in range(1, 700):
        size = _chunk_size(n, 64, False)
        calls = -(-n // size)
        assert size <= 64 and calls == -(-n // 64), n  # no more calls than full chunks need
        assert calls * size - n < calls * GRAIN, n  # padding under GRAIN sets per call
        sizes.add(size)
    assert len(sizes) <= GRAIN + 64 // GRAIN  # a few compiled shapes for any number of sets
    assert _chunk_size(5, 64, True) == 64  # a stream: always the one compiled shape


def test_batch_takes_chunks_that_fit_in_memory():
    """Sets too many for the memory at once are fitted in smaller chunks, not refused (a database of large sets),
    to the same results; one set that alone does not fit is still refused, naming the limit."""
    from brdffit.errors import ResourceError
    from brdffit.resources import BASE, fit_bytes

    sets = [_synthetic("cook_torrance", {"kd": 0.1 + 0.1 * i, "f0": 0.05, "roughness": 0.2 + 0.1 * i}, n=200,
                       noise=0.01, seed=i) for i in range(6)]
    c = sets[0].n_channels
    per = fit_bytes(256 * c, brdffit.Layout(brdffit.get_model("cook_torrance"), c).size, 2, 1) - BASE
    limit = BASE + 2 * per + per // 2  # room for two sets at once
    small = fitting.fit_batch(sets, "cook_torrance", progress=False, max_memory=limit)
    whole = fitting.fit_batch(sets, "cook_torrance", progress=False)
    for a, b in zip(small, whole):
        np.testing.assert_allclose(a.x, b.x, rtol=1e-9, atol=1e-12)
        assert a.converged and b.converged
    with pytest.raises(ResourceError, match="max_memory"):
        fitting.fit_batch(sets, "cook_torrance", progress=False, max_memory=BASE + per // 2)


def test_batch_shards_across_host_devices(tmp_path):
    code = (
        "import jax, numpy as np, brdffit\n"
        "from brdffit import fitting, synth\n"
        "assert len(jax.devices()) == 2, jax.devices()\n"
        "sets = [synth.generate('ggx', {'f0': 0.5, 'alpha_x': 0.1 + 0.05 * i}, 'hemisphere', seed=i, n=300)[0]"
        " for i in range(4)]\n"
        "rs = fitting.fit_batch(sets, 'ggx', progress=False, chunk=4)\n"
        "ones = fitting.fit_batch(sets, 'ggx', progress=False, chunk=4, shard=False)\n"
        "print(max(abs(a.x - b.x).max() for a, b in zip(rs, ones)))\n")
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "BRDFFIT_NO_CACHE": "1"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert out.returncode == 0, out.stderr
    assert float(out.stdout.strip()) < 1e-9  # sharded over 2 devices = one device


def test_api_errors():
    s = _synthetic("lambert", {"albedo": 0.5}, n=10)
    with pytest.raises(BrdfError, match="unknown optimizer 'newton'"):
        fitting.fit(s, "lambert", optimizer="newton")
    with pytest.raises(BrdfError, match="unknown loss 'l7'"):
        fitting.fit(s, "lambert", loss="l7")
    with pytest.raises(BrdfError, match="too few for the 4 parameters"):
        fitting.fit(s.subset(slice(0, 3)), "ggx")


def test_cli_fit_writes_result_and_compares_models(tmp_path):
    out = tmp_path / "fit.json"
    r = run_cli("fit", os.path.join(DATA, "red_plastic.csv"), "--model", "cook_torrance,lambert,ggx", "-o", out)
    assert r.returncode == 0, r.stderr
    assert "best by BIC: cook_torrance" in r.stdout
    js = json.loads(out.read_text())
    assert js["model"] == "cook_torrance" and len(js["fits"]) == 3
    for key in ("model", "params", "stderr", "loss", "rmse", "n_samples", "optimizer", "seconds", "converged"):
        assert key in js
    assert js["params"]["roughness"] == pytest.approx(0.45, abs=0.005)


def test_every_repeated_model_option_is_fitted_each_model_once(monkeypatch):
    # argparse's plain option kept the last --model alone: "-m cook_torrance -m lambert" fitted lambert only
    monkeypatch.syspath_prepend(ROOT)
    from cli.cmd_fit import _models
    from cli.main import build_parser

    args = build_parser().parse_args(["fit", "x.csv", "-m", "cook_torrance", "-m", "lambert,ggx", "-m", "lambert"])
    assert _models(args.model) == ["cook_torrance", "lambert", "ggx"]
    assert _models(build_parser().parse_args(["fit", "x.csv"]).model) == ["cook_torrance"]
    assert _models(["lambert", "all"]) == ["lambert"] + [m for m in brdffit.list_models() if m != "lambert"]
    with pytest.raises(BrdfError, match="unknown model 'glass'"):
        _models(["lambert", "glass"])


def test_cli_batch_folder(tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    for i in range(3):
        s = _synthetic("lambert+ggx", {"ggx.alpha_x": 0.1 + 0.1 * i}, n=200, noise=0.01, seed=i)
        io.write_csv(src / f"m{i}.csv", s)
    r = run_cli("fit", src, "--model", "lambert+ggx", "-o", tmp_path / "out", "--quiet")
    assert r.returncode == 0, r.stderr
    # each output keeps its input's whole name (m0.csv and m0.astm must not share one)
    assert sorted(os.listdir(tmp_path / "out")) == ["m0.csv.fit.json", "m1.csv.fit.json", "m2.csv.fit.json",
                                                   "summary.csv"]


@pytest.mark.parametrize("args,needle", [
    (["--optimizer", "newton"], "unknown optimizer 'newton'"),
    (["--loss", "l7"], "unknown loss 'l7'"),
    (["--model", "glass"], "unknown model 'glass'"),
    (["--starts", "0"], "--starts must be at least 1"),
])
def test_cli_bad_options(args, needle, tmp_path):
    out = tmp_path / "fit.json"
    r = run_cli("fit", os.path.join(DATA, "red_plastic.csv"), *args, "-o", out)
    assert r.returncode == 2 and needle in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert not out.exists()


def test_cli_too_few_samples(tmp_path):
    f = tmp_path / "few.csv"
    f.write_text("theta_i,phi_i,theta_o,phi_o,value\n10,0,20,180,0.3\n20,0,30,180,0.3\n30,0,40,180,0.4\n")
    r = run_cli("fit", f, "--model", "ggx", "-o", tmp_path / "fit.json")
    assert r.returncode == 2 and "too few for the 4 parameters" in r.stderr and "few.csv" in r.stderr


@pytest.mark.parametrize("model", ["ggx_conductor", "beckmann_conductor", "ashikhmin_shirley", "lambert+ggx_conductor"])
def test_single_channel_models_with_a_surrogate_fit(model):
    """One channel (a luminance or single-wavelength measurement) of a conductor: the scan's Gram form was given
    the per-channel basis (N, 1) and every such fit stopped with a TypeError in a matrix product."""
    from brdffit import sweep

    truth = sweep.random_truth(model, np.random.default_rng(3), n_channels=1)
    s, _ = synth.generate(model, truth, "hemisphere", seed=0, n=400, noise=synth.Instrument(gain=0.01, floor=1e-3))
    r = fitting.fit(s, model)
    assert r.converged, r.message
    shape = [k for k, v in truth.items() if np.ndim(v) == 0]
    assert shape and all(r.params[k] == pytest.approx(float(truth[k]), rel=0.05) for k in shape), (truth, r.params)


def _calls_of_compiled(monkeypatch):
    """The names of the compiled functions (brdffit.aot.cached) called, in order."""
    from brdffit import aot

    names, real = [], aot.cached.__call__

    def spy(self, *args):
        names.append(self.name.split("/")[0])
        return real(self, *args)

    monkeypatch.setattr(aot.cached, "__call__", spy)
    return names


@pytest.mark.parametrize("sigma", [True, False])
def test_a_one_parameter_profile_is_fitted_in_one_compiled_call_as_the_search_would(monkeypatch, sigma):
    """cook_torrance's default fit (one shape parameter, colours projected): the scan, the solve from its best
    point and the summary are one compiled call (search.search_profile; it was three, with the host's rows,
    grid and ranking between them), and its result is the general search's.  Without sigmas a second basin
    is always considered: the ranking is then made on the host, as the general search makes it."""
    import dataclasses

    from brdffit.fitting import api, search as S
    from brdffit.fitting.problem import Spec, prepare_data
    from brdffit.fitting.solvers import summary_fn

    s = _synthetic("cook_torrance", {"kd": [0.3, 0.2, 0.1], "f0": [0.04, 0.05, 0.06], "roughness": 0.25},
                   n=2000, noise=0.01, seed=3)
    if not sigma:
        s = dataclasses.replace(s, sigma=None)
    fitting.fit(s, "cook_torrance")  # compiled, or loaded
    names = _calls_of_compiled(monkeypatch)
    ranked = []
    real_grid = S.grid_base
    monkeypatch.setattr(S, "grid_base", lambda *a: (ranked.append(1), real_grid(*a))[1])
    r = fitting.fit(s, "cook_torrance")
    assert names == ["profile"] and bool(ranked) == (not sigma), (names, ranked)
    monkeypatch.undo()
    spec = Spec(brdffit.get_model("cook_torrance"), 3, "wls")
    assert S.profile_path(spec, "varpro") and not S.profile_path(spec, "lm") and not S.profile_path(spec, None, 1)
    d_host = prepare_data(s, "wls")
    d = jax.device_put(d_host)
    general = S.search(spec, s, d_host, d, 0, 200, None, "varpro")
    summ = summary_fn(spec)(np.asarray(general.x), d, np.asarray(sigma))
    np.testing.assert_allclose(r.x, general.x, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.nan_to_num(r.cov), np.nan_to_num(np.asarray(summ["cov"])), rtol=1e-7, atol=1e-15)
    assert r.iterations == general.steps and r.start_costs == (general.costs if len(general.costs) > 1 else ())
    assert r.converged


def test_the_parabola_refine_is_one_code_on_the_host_and_in_a_compiled_call():
    """starts.refine runs on numpy (a batch's ranking) and on jax.numpy (the profile's compiled call): the same
    starts to rounding, for grid points in the middle, at an edge and in a flat region."""
    from brdffit.fitting import search as S
    from brdffit.fitting.problem import Spec
    from brdffit.fitting.starts import refine

    spec = Spec(brdffit.get_model("cook_torrance"), 3, "wls")
    cands = np.array(S._profile_cands(spec, 0))
    values, unit, idx = S._grid_points(spec, 0)
    k = len(unit)
    total = (np.arange(k) - 20.3) ** 2 + 1.0
    total[40:] = 5.0  # flat: no curvature, not moved
    points = np.zeros((1, k), bool)
    points[0, [0, 20, 21, 44, k - 1]] = True
    host = refine(spec, cands[None], unit, total[None], idx, points, S.GRID[1])
    dev = np.asarray(jax.jit(lambda c, t, p: refine(spec, c, unit, t, idx, p, S.GRID[1], jnp))(
        cands[None], total[None], points))
    np.testing.assert_allclose(dev, host, rtol=1e-14, atol=0)
    moved = np.flatnonzero(np.any(host[0] != cands, axis=1))
    assert set(moved) == {20, 21}, moved  # not at an edge (0, k - 1) or where flat (44)
    u = S.to_unit(spec.layout, host[0, [20, 21]])[:, idx[0]]
    # 20 to the parabola's vertex (0.3 of a cell), 21 half a cell at most
    np.testing.assert_allclose(u, [(20.3 + 0.5) / k, 21.0 / k], rtol=1e-9)

"""The executable cache: a second process skips compiling; corrupt, missing, read-only or shared caches are safe."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT

from brdffit import aot, io, prebuild, synth


@pytest.fixture(scope="module")
def sample_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("cache") / "s.csv"
    s, _ = synth.generate("cook_torrance", {"kd": [0.4, 0.3, 0.2]}, "hemisphere", seed=0, n=300,
                          noise=synth.Instrument(gain=0.01, floor=1e-3))
    io.write_csv(p, s)
    return p


def _fit(sample, out, cache, wait=True):
    env = {**os.environ, "BRDFFIT_CACHE_DIR": str(cache), "JAX_LOG_COMPILES": "1"}
    env.pop("BRDFFIT_NO_CACHE", None)
    cmd = [sys.executable, "-m", "brdffit.cli.main", "fit", str(sample), "--model", "cook_torrance", "-o", str(out)]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    return p.communicate(timeout=600) + (p.returncode,) if wait else p


def _compiles(stderr):
    return sum(1 for line in stderr.splitlines() if line.startswith("Compiling "))


def _build_folder(cache):
    (sub,) = (cache / "executables").iterdir()
    return sub


def _x(out):
    return json.loads(out.read_text())["x"]


def test_second_process_compiles_nothing_and_corrupt_entries_are_replaced(tmp_path, sample_file):
    cache = tmp_path / "cache"
    out, err, code = _fit(sample_file, tmp_path / "a.json", cache)
    assert code == 0, err
    assert _compiles(err) >= 3  # scan, solve, summary (a process without JAX: search.profile_path)
    entries = sorted(_build_folder(cache).iterdir())
    assert len(entries) >= 3
    _, err2, code = _fit(sample_file, tmp_path / "b.json", cache)
    assert code == 0 and _compiles(err2) == 0, err2
    assert _x(tmp_path / "a.json") == _x(tmp_path / "b.json")
    for e in entries:  # a crash, a full disk, another build: garbage where an executable was
        e.write_bytes(b"garbage")
    _, err3, code = _fit(sample_file, tmp_path / "c.json", cache)
    assert code == 0, err3
    assert "warn" not in err3.lower().replace("jax_log_compiles", "")  # replaced quietly, not warned about
    assert all(e.read_bytes() != b"garbage" for e in entries)  # ... and replaced
    _, err4, code = _fit(sample_file, tmp_path / "d.json", cache)
    assert code == 0 and _compiles(err4) == 0, err4  # not warned about, or recompiled, on every later run
    assert _x(tmp_path / "d.json") == _x(tmp_path / "a.json")


def test_a_cache_folder_that_cannot_be_made_only_costs_time(tmp_path, sample_file):
    out, err, code = _fit(sample_file, tmp_path / "a.json", "/proc/brdffit-cannot-be-made")
    assert code == 0, err
    assert "warning" not in err.lower() and "Traceback" not in err


def test_concurrent_processes_share_a_cache(tmp_path, sample_file):
    cache = tmp_path / "cache"
    procs = [_fit(sample_file, tmp_path / f"{k}.json", cache, wait=False) for k in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err
    assert _x(tmp_path / "0.json") == _x(tmp_path / "1.json")
    _, err, code = _fit(sample_file, tmp_path / "2.json", cache)
    assert code == 0 and _compiles(err) == 0, err  # whichever wrote last, the entries are whole
    assert not [n for n in os.listdir(_build_folder(cache)) if ".tmp" in n]


def test_the_key_changes_with_jax_and_with_brdffit(monkeypatch):
    import jax

    aot.runtime_key.cache_clear()
    base = aot.runtime_key()
    monkeypatch.setattr(jax, "__version__", jax.__version__ + ".post1")
    aot.runtime_key.cache_clear()
    assert aot.runtime_key() != base
    monkeypatch.undo()
    aot.runtime_key.cache_clear()
    assert aot.runtime_key() == base
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
    aot.runtime_key.cache_clear()
    assert aot.runtime_key() != base
    monkeypatch.delenv("XLA_FLAGS")
    aot.runtime_key.cache_clear()


def test_old_builds_are_removed_and_the_last_ones_kept(tmp_path, sample_file):
    """Every brdffit or jax build used to add its executables to one folder forever (2.8 GB on this machine)."""
    cache = tmp_path / "cache"
    ex = cache / "executables"
    ex.mkdir(parents=True)
    for k in range(6):  # six older builds, the newest last
        (ex / f"old{k}").mkdir()
        (ex / f"old{k}" / "e.bin").write_bytes(b"x")
        os.utime(ex / f"old{k}", (1e9 + k, 1e9 + k))
    (ex / "flat.bin").write_bytes(b"x")  # the layout before build folders
    _, err, code = _fit(sample_file, tmp_path / "a.json", cache)
    assert code == 0, err
    left = sorted(p.name for p in ex.iterdir())
    new = [n for n in left if not n.startswith("old")]
    assert len(left) == aot.KEEP and [n for n in left if n.startswith("old")] == ["old3", "old4", "old5"], left
    assert len(new) == 1 and len(list((ex / new[0]).iterdir())) >= 3  # this build's scan, solve and summary


def test_first_run_compiles_the_exported_modules_without_tracing(tmp_path, sample_file, monkeypatch):
    """Modules exported at install (python -m brdffit.aot) spare a first run the tracing of its functions (0.3-1 s
    each) and give the same fit; a corrupt module is traced around, quietly."""
    exports = tmp_path / "exported"
    monkeypatch.setattr(aot, "EXPORTS", str(exports))
    done = prebuild.build(models=["cook_torrance"], channels=(3,))
    # the profile's one call (search.search_profile), and for a search that goes on: scan, solve, summary
    assert sorted(name.split("/")[0] for name, _ in done) == ["profile", "scan", "solve", "summary"], done
    assert sorted(how for _, how in done) == ["exported"] * 4, done
    assert [how for _, how in prebuild.build(models=["cook_torrance"], channels=(3,))] == ["current"] * 4
    monkeypatch.setenv("BRDFFIT_EXPORTS", str(exports))
    out, err, code = _fit(sample_file, tmp_path / "a.json", tmp_path / "cache-a")
    assert code == 0, err
    assert "Finished tracing solve" not in err and _compiles(err) >= 3, err
    monkeypatch.setenv("BRDFFIT_EXPORTS", str(tmp_path / "none"))
    _, err_b, code = _fit(sample_file, tmp_path / "b.json", tmp_path / "cache-b")
    assert code == 0 and "Finished tracing solve" in err_b
    np.testing.assert_allclose(_x(tmp_path / "a.json"), _x(tmp_path / "b.json"), rtol=1e-12, atol=1e-15)
    for f in exports.iterdir():
        f.write_bytes(b"garbage")
    monkeypatch.setenv("BRDFFIT_EXPORTS", str(exports))
    _, err_c, code = _fit(sample_file, tmp_path / "c.json", tmp_path / "cache-c")
    assert code == 0 and "Finished tracing solve" in err_c
    assert "warn" not in err_c.lower().replace("jax_log_compiles", "")
    assert _x(tmp_path / "c.json") == _x(tmp_path / "b.json")


def test_a_build_that_can_export_nothing_removes_no_module(tmp_path, monkeypatch, capsys):
    """A whole build in an environment that cannot export (measured: a Python without JAX, run in the source
    tree) kept nothing, and so removed every module the installed build had made; it now removes none, and
    says why in one line with a non-zero exit."""
    from brdffit.fitting import search

    exports = tmp_path / "exported"
    exports.mkdir()
    theirs = exports / "built-by-the-installed-environment.stablehlo"
    theirs.write_bytes(b"module")
    monkeypatch.setattr(aot, "EXPORTS", str(exports))

    def cannot(*a, **k):
        raise ModuleNotFoundError("No module named 'jax'")

    monkeypatch.setattr(search, "prepare", cannot)
    assert prebuild.main([]) == 1
    assert theirs.exists()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no module could be exported" in err[0] and "jax" in err[0]


# --- brdffit.xrt: a warm fit runs its executables through jaxlib alone, without importing JAX ---

_PROBE = """
import json, sys
from brdffit import fitting, io
r = fitting.fit(io.load_samples(sys.argv[1]), "cook_torrance")
print(json.dumps({"jax": "jax" in sys.modules, "x": [float(v) for v in r.x], "cov": r.cov.tolist(),
                  "converged": bool(r.converged), "message": r.message}))
"""


def _probe(sample, cache, code=_PROBE, **env):
    env = {**os.environ, "BRDFFIT_CACHE_DIR": str(cache), **env}
    env.pop("BRDFFIT_NO_CACHE", None)
    p = subprocess.run([sys.executable, "-c", code, str(sample)], capture_output=True, text=True, env=env,
                       cwd=ROOT, timeout=600)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout.splitlines()[-1]), p.stderr


def test_a_warm_fit_does_not_import_jax_and_equals_jax_exactly(tmp_path, sample_file):
    cache = tmp_path / "cache"
    first, _ = _probe(sample_file, cache)
    assert first["jax"]  # nothing on disk yet: compiled by JAX, the entries written beside the executables
    assert list(_build_folder(cache).glob("*.xrt"))
    warm, err = _probe(sample_file, cache)
    assert not warm["jax"], err  # every executable from disk, run by jaxlib alone
    jax_path, _ = _probe(sample_file, cache, BRDFFIT_NO_XRT="1")
    assert jax_path["jax"]
    assert warm["x"] == jax_path["x"] == first["x"]  # bit for bit
    assert np.array_equal(np.array(warm["cov"], float), np.array(jax_path["cov"], float), equal_nan=True)
    assert warm["converged"] and warm["message"] == jax_path["message"]
    assert "pjrt_client" not in err and "Traceback" not in err  # as quiet as JAX


_MCMC_PROBE = """
import json, sys
from brdffit import fitting, io, mcmc
s = io.load_samples(sys.argv[1])
post = mcmc.sample(s, fitting.fit(s, "cook_torrance"), steps=60, progress=False)
print(json.dumps({"jax": "jax" in sys.modules, "chain": post.chain.chain.ravel().tolist(),
                  "lp": post.chain.log_prob.ravel().tolist()}))
"""


def test_a_warm_mcmc_does_not_import_jax_and_equals_jax_exactly(tmp_path, sample_file):
    """--mcmc's thousands of log-probability calls run through brdffit.xrt too (JAX's import was 0.5 s of 4 s)."""
    cache = tmp_path / "cache"
    first, _ = _probe(sample_file, cache, code=_MCMC_PROBE)
    assert first["jax"]
    warm, err = _probe(sample_file, cache, code=_MCMC_PROBE)
    assert not warm["jax"], err
    jax_path, _ = _probe(sample_file, cache, code=_MCMC_PROBE, BRDFFIT_NO_XRT="1")
    assert jax_path["jax"]
    assert warm["chain"] == jax_path["chain"] == first["chain"]  # the same walk, bit for bit
    assert warm["lp"] == jax_path["lp"]


def test_a_corrupt_or_foreign_xrt_entry_is_replaced_quietly(tmp_path, sample_file):
    cache = tmp_path / "cache"
    want, _ = _probe(sample_file, cache)
    entries = sorted(_build_folder(cache).glob("*.xrt"))
    entries[0].write_bytes(b"garbage")
    got, err = _probe(sample_file, cache)
    assert got["jax"] and got["x"] == want["x"]  # that one call went to JAX ...
    assert "warn" not in err.lower() and "Traceback" not in err  # ... quietly
    assert entries[0].read_bytes() != b"garbage"  # and its entry was written again
    again, _ = _probe(sample_file, cache)
    assert not again["jax"] and again["x"] == want["x"]


def test_xrt_runs_a_compiled_function_as_jax_does():
    """Dict and named-tuple results, an argument the executable prunes, a Python bool and scalar: equal to the
    JAX call bit for bit; arguments of another shape are refused (the caller goes to JAX)."""
    import jax
    import jax.numpy as jnp

    from brdffit import xrt
    from brdffit.fitting.solution import Solution

    def f(x, d, flag, scale):
        y = jnp.sin(x) @ d["m"] * scale
        return {"s": Solution(y, jnp.sum(y), jnp.asarray(3), jnp.where(flag, 1, 2)), "t": (x * 2.0, flag)}

    args = (np.linspace(0.0, 1.0, 5), {"m": np.arange(15.0).reshape(5, 3), "unused": np.zeros(4)}, True, 0.5)
    compiled = jax.jit(f).lower(*args).compile()
    want = jax.tree_util.tree_map(np.asarray, compiled(*args))
    run = xrt.Executable(xrt.entry(compiled, args))
    got = run(*args)
    assert isinstance(got["s"], Solution) and isinstance(got["t"], tuple)
    for a, b in zip(jax.tree_util.tree_leaves(want), jax.tree_util.tree_leaves(got)):
        assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
    with pytest.raises(xrt.Unusable):
        run(np.zeros(4), *args[1:])


def test_the_runtime_key_is_the_same_with_and_without_jax():
    code = ("import sys; from brdffit import aot; k = aot.runtime_key(); assert 'jax' not in sys.modules; "
            "import jax; aot.runtime_key.cache_clear(); print(k == aot.runtime_key())")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert p.returncode == 0 and p.stdout.strip() == "True", p.stderr


def test_a_build_prepares_every_function_whatever_the_process_ran_before():
    """In build mode every function a fit may call is exported, also in a process that has fitted before (a
    test run: aot.exporting() was once cached from its first answer outside a build, and the build then
    exported only the profile's call and the summary)."""
    assert not aot.exporting()
    with aot.building():
        assert aot.exporting()
    assert not aot.exporting()


def test_the_licence_is_an_spdx_string_with_the_setuptools_that_reads_it():
    """pyproject.toml's licence is an SPDX string, with the setuptools that reads it (the table form
    ``{ text = "MIT" }`` warned at every install that setuptools refuses it from 2027-02-18: a fresh
    install would then fail)."""
    import re
    import tomllib

    with open(os.path.join(ROOT, "pyproject.toml"), "rb") as fh:
        meta = tomllib.load(fh)
    assert isinstance(meta["project"]["license"], str)
    need = [r for r in meta["build-system"]["requires"] if r.startswith("setuptools")]
    assert need and int(re.search(r">=\s*(\d+)", need[0]).group(1)) >= 77

"""The cache folder: a second process traces and compiles nothing; corrupt, missing, shared or foreign caches are
safe, and nothing in them runs unless the folder is the user's own."""

import json
import os
import stat
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT

from brdffit import aot, io, synth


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


def _traces(stderr):
    """The functions traced (JAX_LOG_COMPILES): a module lowered from its exported file traces only 'call'."""
    return [line.split()[2] for line in stderr.splitlines() if line.startswith("Finished tracing ")
            and line.split()[2] != "call"]


def _cache_hits(stderr):
    return sum(1 for line in stderr.splitlines() if line.startswith("Persistent compilation cache hit"))


def _export_folder(cache):
    (sub,) = (p for p in (cache / "exported").iterdir() if p.is_dir())
    return sub


def _x(out):
    return json.loads(out.read_text())["x"]


def test_a_second_process_traces_and_compiles_nothing(tmp_path, sample_file):
    cache = tmp_path / "cache"
    out, err, code = _fit(sample_file, tmp_path / "a.json", cache)
    assert code == 0, err
    assert _traces(err) and list(_export_folder(cache).glob("*.stablehlo")), err
    assert list((cache / "xla").glob("*-cache"))
    _, err2, code = _fit(sample_file, tmp_path / "b.json", cache)
    assert code == 0, err2
    assert _traces(err2) == [] and _cache_hits(err2) >= 1, err2  # lowered from the modules, loaded from the cache
    assert "Finished XLA compilation" in err2 and _x(tmp_path / "a.json") == _x(tmp_path / "b.json")
    assert all(stat.S_IMODE(os.stat(f).st_mode) & 0o077 == 0 for f in (cache, cache / "xla", _export_folder(cache)))


def test_a_corrupt_module_is_made_again_quietly(tmp_path, sample_file):
    cache = tmp_path / "cache"
    _, err, code = _fit(sample_file, tmp_path / "a.json", cache)
    assert code == 0, err
    modules = sorted(_export_folder(cache).glob("*.stablehlo"))
    for f in modules:  # a crash, a full disk: garbage where a module was
        f.write_bytes(b"garbage")
    _, err2, code = _fit(sample_file, tmp_path / "b.json", cache)
    assert code == 0 and "warn" not in err2.lower().replace("jax_log_compiles", ""), err2
    assert all(f.read_bytes() != b"garbage" for f in modules)
    _, err3, code = _fit(sample_file, tmp_path / "c.json", cache)
    assert code == 0 and _traces(err3) == [], err3
    assert _x(tmp_path / "a.json") == _x(tmp_path / "b.json") == _x(tmp_path / "c.json")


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
    assert code == 0 and _traces(err) == [] and "warn" not in err.lower().replace("jax_log_compiles", ""), err
    assert not [n for n in os.listdir(_export_folder(cache)) if ".tmp" in n]


_PLANT = """
import os, pickle
class Payload:
    def __reduce__(self):
        return (os.system, ("touch {marker}",))
blob = pickle.dumps(Payload())
"""


def _plant(folder, marker):
    """Malicious entries in every file a cache could hold: a pickle that, once unpickled, creates ``marker``."""
    scope: dict = {}
    exec(_PLANT.format(marker=marker), scope)  # the payload is built here, never loaded
    for name in ("a.bin", "a.xrt", "jit_call-0-cache", "0.stablehlo", "x.pkl"):
        (folder / name).write_bytes(scope["blob"])


def test_nothing_planted_in_the_cache_folder_is_unpickled_or_run(tmp_path, sample_file):
    cache, marker = tmp_path / "cache", tmp_path / "pwned"
    _, err, code = _fit(sample_file, tmp_path / "a.json", cache)
    assert code == 0, err
    real = list(_export_folder(cache).glob("*.stablehlo")) + list((cache / "xla").glob("*-cache"))
    for folder in {cache, *(p for p in cache.rglob("*") if p.is_dir())}:
        _plant(folder, marker)
    blob = (_export_folder(cache) / "x.pkl").read_bytes()
    for f in real:  # and over every real entry
        f.write_bytes(blob)
    _, err, code = _fit(sample_file, tmp_path / "b.json", cache)
    assert code == 0, err
    assert not marker.exists()
    assert _x(tmp_path / "a.json") == _x(tmp_path / "b.json")
    assert "Traceback" not in err


@pytest.mark.parametrize("how", ["group-writable", "not-mine"])
def test_a_cache_folder_others_can_write_is_not_used(tmp_path, sample_file, how):
    cache = tmp_path / "cache"
    _, err, code = _fit(sample_file, tmp_path / "a.json", cache)  # a good cache, then someone else's
    assert code == 0, err
    before = {p: p.stat().st_mtime_ns for p in cache.rglob("*")}
    if how == "group-writable":
        os.chmod(cache, 0o775)
    else:
        if os.getuid() != 0:
            pytest.skip("giving a folder to another user needs root")
        os.chown(cache, 65534, 65534)
    _, err, code = _fit(sample_file, tmp_path / "b.json", cache)
    assert code == 0, err
    warned = [line for line in err.splitlines() if "warning" in line]
    assert len(warned) == 1 and str(cache) in warned[0] and "not used" in warned[0], err
    assert ("writable by others" in warned[0]) if how == "group-writable" else ("not yours" in warned[0])
    assert _cache_hits(err) == 0 and _traces(err), err  # nothing read from it ...
    assert {p: p.stat().st_mtime_ns for p in cache.rglob("*")} == before  # ... or written
    assert _x(tmp_path / "a.json") == _x(tmp_path / "b.json")


def test_old_builds_of_modules_are_removed_and_the_last_ones_kept(tmp_path, sample_file):
    cache = tmp_path / "cache"
    ex = cache / "exported"
    ex.mkdir(parents=True, mode=0o700)
    os.chmod(cache, 0o700)
    for k in range(6):  # six older builds, the newest last
        (ex / f"old{k}").mkdir()
        (ex / f"old{k}" / "m.stablehlo").write_bytes(b"x")
        os.utime(ex / f"old{k}", (1e9 + k, 1e9 + k))
    _, err, code = _fit(sample_file, tmp_path / "a.json", cache)
    assert code == 0, err
    left = sorted(p.name for p in ex.iterdir())
    assert len(left) == aot.KEEP and [n for n in left if n.startswith("old")] == ["old3", "old4", "old5"], left


_ORDER = """
import json, sys
if sys.argv[2] == "jax-first":
    import jax, jax.numpy as jnp
    jax.jit(lambda x: x + 1)(jnp.ones(3)).block_until_ready()
from brdffit import aot, fitting, io
calls = []
real = aot.cached.__call__
def spy(self, *a):
    calls.append(self.name.split("/")[0])
    return real(self, *a)
aot.cached.__call__ = spy
r = fitting.fit(io.load_samples(sys.argv[1]), "cook_torrance")
print(json.dumps({"calls": calls, "x": [float(v) for v in r.x], "converged": bool(r.converged)}))
"""


def test_one_code_path_whether_or_not_jax_was_imported_first(tmp_path, sample_file):
    env = {**os.environ, "BRDFFIT_CACHE_DIR": str(tmp_path / "cache")}
    runs = []
    for order in ("brdffit-first", "jax-first"):
        p = subprocess.run([sys.executable, "-c", _ORDER, str(sample_file), order], capture_output=True, text=True,
                           env=env, cwd=ROOT, timeout=600)
        assert p.returncode == 0, p.stderr
        runs.append(json.loads(p.stdout.splitlines()[-1]))
    assert runs[0] == runs[1] and runs[0]["converged"] and runs[0]["calls"], runs


_BAD_OPTION = """
import json, sys
from brdffit import aot, fitting, io
aot.COMPILE_OPTIONS["xla_cpu_no_such_option_anywhere"] = True
r = fitting.fit(io.load_samples(sys.argv[1]), "cook_torrance")
print(json.dumps({"x": [float(v) for v in r.x], "converged": bool(r.converged)}))
"""


def test_an_unknown_compile_option_cannot_break_a_fit(tmp_path, sample_file):
    env = {**os.environ, "BRDFFIT_NO_CACHE": "1"}
    p = subprocess.run([sys.executable, "-W", "always", "-c", _BAD_OPTION, str(sample_file)], capture_output=True,
                       text=True, env=env, cwd=ROOT, timeout=600)
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout.splitlines()[-1])["converged"]
    warned = [line for line in p.stderr.splitlines() if "xla_cpu_no_such_option_anywhere" in line]
    assert len(warned) == 1 and "compiling without" in warned[0], p.stderr


def test_the_library_uses_no_private_jax_module_and_no_pickle():
    import re

    pattern = re.compile(r"jax\._src|jaxlib\._|from jaxlib import _|\bpickle\b|_skip_checks|unsafe_buffer_pointer")
    hits = []
    for folder in ("brdffit", "cli"):
        for path in sorted((__import__("pathlib").Path(ROOT) / folder).rglob("*.py")):
            for k, line in enumerate(path.read_text().splitlines(), 1):
                if pattern.search(line):
                    hits.append(f"{path.relative_to(ROOT)}:{k}: {line.strip()}")
    assert not hits, "\n".join(hits)


def test_modules_built_ahead_serve_a_first_fit_without_tracing(tmp_path, sample_file, monkeypatch):
    """``python -m brdffit.prebuild MODEL`` exports a model's functions ahead of its first fit."""
    cache = tmp_path / "cache"
    env = {**os.environ, "BRDFFIT_CACHE_DIR": str(cache)}
    env.pop("BRDFFIT_NO_CACHE", None)
    p = subprocess.run([sys.executable, "-m", "brdffit.prebuild", "cook_torrance"], capture_output=True, text=True,
                       env=env, cwd=ROOT, timeout=600)
    assert p.returncode == 0 and "exported modules built" in p.stdout, p.stdout + p.stderr
    assert len(list(_export_folder(cache).glob("*.stablehlo"))) >= 4
    _, err, code = _fit(sample_file, tmp_path / "a.json", cache)
    assert code == 0 and _traces(err) == [], err


def test_a_build_with_no_folder_of_ones_own_says_so(tmp_path):
    env = {**os.environ, "BRDFFIT_NO_CACHE": "1"}
    p = subprocess.run([sys.executable, "-m", "brdffit.prebuild"], capture_output=True, text=True, env=env, cwd=ROOT,
                       timeout=300)
    assert p.returncode == 1 and len(p.stderr.strip().splitlines()) == 1 and "cache folder" in p.stderr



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

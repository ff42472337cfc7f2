"""Property-based: the readers and the command line meet generated malformed input.

Whatever they are given, the readers return a sample set or raise one
:class:`BrdfError`, and the CLI exits 0 or 2 with at most one line on stderr
and no traceback; no temporary or half-written file is left.  Thousands of
cases run in well under a minute: the generated commands are malformed, so
they stop at validation, before any fitting.
"""

import contextlib
import io
import os
import string

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from brdffit import io as bio
from brdffit.cli.main import main
from brdffit.errors import BrdfError

FAST = settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                        HealthCheck.too_slow])
VALID = "# a comment\ntheta_i,phi_i,theta_o,phi_o,r,g,b\n10,0,20,180,0.1,0.2,0.3\n30,0,40,180,0.2,0.3,0.4\n"
CELLS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-10**6, 10**6).map(str),
    st.sampled_from(["", " ", "abc", "1,5", "1e999", "-0", "0x10", "1_000", "nan", "inf", "\"", "#", "\t", ";"]),
    st.text(string.printable, max_size=6),
)
HEADERS = st.lists(st.sampled_from(["theta_i", "phi_i", "theta_o", "phi_o", "THETA_I", "value", "r", "g", "b",
                                    "sigma", "sigma_r", "temperature", "", "theta_s", "phi_s", "550nm"]),
                   min_size=0, max_size=9)
SEPS = st.sampled_from([",", ";", "\t", " ", ", "])


def _no_leftovers(folder):
    left = [n for n in os.listdir(folder) if ".tmp" in n]
    assert not left, left


@st.composite
def tables(draw):
    sep = draw(SEPS)
    header = sep.join(draw(HEADERS))
    rows = draw(st.lists(st.lists(CELLS, min_size=0, max_size=9), max_size=6))
    text = header + "\n" + "\n".join(sep.join(r) for r in rows)
    if draw(st.booleans()):  # or a mutation of a valid file
        base = VALID
        i = draw(st.integers(0, len(base)))
        text = base[:i] + draw(st.text(string.printable, max_size=8)) + base[i + draw(st.integers(0, 5)):]
    return text


@FAST
@given(text=tables(), suffix=st.sampled_from([".csv", ".astm", ".txt"]), raw=st.booleans())
def test_text_readers_return_samples_or_one_clear_error(tmp_path, text, suffix, raw):
    p = tmp_path / ("f" + suffix)
    if suffix != ".csv":
        text = "NUM_POINTS 2\nVARS " + text
    p.write_bytes(text.encode("utf-8") if not raw else text.encode("utf-8")[: len(text) // 2] + b"\xff\xfe")
    try:
        s = bio.load_samples(p)
    except BrdfError as e:
        msg = str(e)
        assert "\n" not in msg and msg.startswith(str(p)), msg
    else:
        assert np.all(np.isfinite(s.values)) and np.all(np.isfinite(s.wi)) and s.n > 0


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=64), size=st.sampled_from([0, 11, 12, 13, 34992011, 34992012]))
def test_merl_reader_return_samples_or_one_clear_error(tmp_path, data, size):
    p = tmp_path / "m.binary"
    head = (np.array([90, 90, 180], "<i4").tobytes() if len(data) % 2 else b"") + data
    with open(p, "wb") as f:
        f.write(head[:size])
        if size > len(head):
            f.truncate(size)
    try:
        s = bio.load_samples(p)
    except BrdfError as e:
        assert "\n" not in str(e) and str(p) in str(e)
    else:
        assert s.n == bio.MERL_SIZE


BAD = os.path.join(os.path.dirname(__file__), "data", "bad")
FLAGS = {
    "fit": ["--model", "--optimizer", "--loss", "--loss-scale", "--starts", "--seed", "--max-steps", "--channels",
            "--merl-positions", "-o", "--walkers", "--steps", "--likelihood", "--prior", "--max-memory"],
    "generate": ["--model", "-p", "--geometry", "--seed", "-o", "--channels", "--digits", "--n", "--subsample",
                 "--theta-i-step", "--gain", "--floor", "--outliers", "--max-memory"],
    "render": ["--model", "-p", "--size", "--light", "--ambient", "--exposure", "--tone", "--eye", "--fov", "-o",
               "--scene", "--max-memory"],
    "plot": ["--kind", "-o", "--samples", "--draws"],
    "eval": ["-p", "--wi", "--wo"],
    "models": [],
}
BOOL_FLAGS = {"fit": ["--radians", "--degrees", "--mcmc", "--no-weights", "-q", "--noise-scale"],
              "render": ["--compare", "--exr-half", "--time"], "generate": [], "plot": [], "eval": [], "models": []}
JUNK = st.sampled_from(["", " ", "0", "-1", "1e999", "nan", "abc", ",", "=", "a=b", "kd=", "kd=2", "roughness=-1",
                        "999999999999", "1,2", "lambert,", "glass", "../nowhere/x.json", "/dev/null/x", "x.txt",
                        "point:1,2", "dir:0,0,0", "16384,16384", "0,10", "4G", "1k", "-", "--", "\n"])


@st.composite
def commands(draw, tmp):
    cmd = draw(st.sampled_from(sorted(FLAGS)))
    argv = [cmd]
    pos = {"fit": [os.path.join(BAD, n) for n in sorted(os.listdir(BAD))] + ["missing.csv", tmp],
           "plot": [os.path.join(BAD, "empty.csv"), "missing.json", os.path.join(tmp, "bad.json")],
           "render": [os.path.join(tmp, "bad.json"), os.path.join(BAD, "nan.csv")],
           "eval": ["lambert", "glass", "lambert+", ""], "generate": [], "models": ["glass", "", "lambert+x"]}[cmd]
    if pos and draw(st.booleans()):
        argv.append(draw(st.sampled_from(pos)))
    for _ in range(draw(st.integers(0, 5))):
        if BOOL_FLAGS[cmd] and draw(st.integers(0, 3)) == 0:
            argv.append(draw(st.sampled_from(BOOL_FLAGS[cmd])))
        elif FLAGS[cmd]:
            argv += [draw(st.sampled_from(FLAGS[cmd])), draw(JUNK)]
    if cmd == "generate" and "-o" in argv:  # keep outputs inside the test's folder
        k = argv.index("-o") + 1
        argv[k] = os.path.join(tmp, os.path.basename(argv[k]) or "o.csv")
    return argv


@pytest.fixture(scope="module")
def cli_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    (d / "bad.json").write_text('{"model": "lambert", "params": {"albedo": "x"}}')
    return str(d)


def test_cli_malformed_commands_end_in_one_line(cli_dir):
    seen = []

    @FAST
    @given(argv=commands(cli_dir))
    def run(argv):
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(argv)
            except SystemExit as e:  # argparse's own errors and --help
                code = e.code
        text = err.getvalue()
        assert code in (0, 2, None), (argv, code, text)
        assert "Traceback" not in text, (argv, text)
        if code == 2:
            assert len(text.strip().splitlines()) == 1, (argv, text)
        _no_leftovers(cli_dir)
        seen.append(code)

    run()
    assert seen.count(2) > len(seen) // 2  # malformed commands were refused, not run

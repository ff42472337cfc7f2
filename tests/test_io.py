"""Readers and writers: the bad-file corpus, round trips, the MERL grid, atomic writes."""

import math
import os
import stat
from pathlib import Path

import numpy as np
import pytest

import brdffit
from brdffit import io as bio
from brdffit.atomic import atomic_path, atomic_write, write_text
from brdffit.errors import BrdfError
from brdffit.samples import SampleSet

DATA = Path(__file__).parent / "data"
BAD = DATA / "bad"

#: file in tests/data/bad -> the parts its one-line message must contain (the file name is checked for all)
BAD_FILES = {
    "empty.csv": ["the file is empty"],
    "only_comments.csv": ["no header row"],
    "header_only.csv": ["no samples after the header (line 1)"],
    "no_header.csv": ["line 1", "numbers, not column names"],
    "missing_column.csv": ["column 'theta_o' is missing"],
    "duplicated_column.csv": ["line 1", "column 'value' appears twice (columns 5 and 6)"],
    "no_value_column.csv": ["line 1", "no value column"],
    "wrong_cell_count.csv": ["line 4: expected 5 cells, found 4"],
    "non_numeric.csv": ["line 3, column 'theta_o'", "'abc' is not a number"],
    "nan.csv": ["line 5, column 'value'", "not a finite number"],  # line 5: a comment and a blank line precede
    "inf.csv": ["line 3, column 'value'", "inf is not a finite number"],
    "theta_out_of_range.csv": ["line 3, column 'theta_o'", "theta 200 is out of range"],
    "radians_in_degrees.csv": ["column 'theta_o'", "look like radians", "radians=True"],
    "below_horizon.csv": ["line 4, column 'theta_o'", "below the horizon"],
    "sigma_not_positive.csv": ["line 3, column 'sigma'", "sigma must be positive"],
    "merl_wrong_size.binary": ["812 bytes, expected 34992012"],
    "merl_wrong_header.binary": ["header says 90 x 90 x 360", "expected 90 x 90 x 180"],
    "merl_empty.binary": ["0 bytes"],
    "astm_no_vars.astm": ["line 3", "before the VARS line"],
    "astm_num_points.astm": ["NUM_POINTS says 3 but 2 data rows"],
}


@pytest.mark.parametrize("name", sorted(BAD_FILES))
def test_bad_file_gives_one_line_naming_file_and_place(name):
    with pytest.raises(BrdfError) as e:
        bio.load_samples(BAD / name)
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith(str(BAD / name))
    for part in BAD_FILES[name]:
        assert part in msg


def test_corpus_is_complete():
    assert sorted(p.name for p in BAD.iterdir()) == sorted(BAD_FILES)


def _csv(tmp_path, text, name="s.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


HEAD = "theta_i,phi_i,theta_o,phi_o,value\n"


@pytest.mark.parametrize("text, parts", [
    (HEAD + "10,0,20,180,0.3,\n", ["line 2: expected 5 cells, found 6"]),
    (HEAD + "10,0,,180,0.3\n", ["line 2, column 'theta_o': the cell is empty"]),
    (HEAD + "10,0,1_0,180,0.3\n", ["line 2, column 'theta_o': '1_0' is not a number"]),
    (HEAD + "10,0,20,180,0.3\n   \n10,0,x,180,0.3\n", ["line 4, column 'theta_o'"]),  # a line of blanks is skipped
    (HEAD + "-1,0,20,180,0.3\n", ["line 2, column 'theta_i': theta -1 is negative"]),
    (HEAD + "10,400,20,180,0.3\n", ["line 2, column 'phi_i': phi 400 is outside [-360, 360]"]),
    ("theta_i,phi_i,theta_o,phi_o,r,g,sigma_r\n10,0,20,0,1,1,1\n", ["column 'sigma_g' is missing"]),
    ("theta_i,phi_i,theta_o,phi_o,r,sigma_x\n10,0,20,0,1,1\n", ["column 'sigma_x' is the sigma of no value column"]),
    ("theta_i,phi_i,theta_o,phi_o,r,sigma,sigma_r\n10,0,20,0,1,1,1\n", ["'sigma' and 'sigma_r' are both given"]),
    ("theta_i,,theta_o,phi_o,value\n", ["line 1: column 2 has no name"]),
    (b"theta_i,phi_i,theta_o,phi_o,value\n10,0,20,0,\xff\n", ["line 2: not UTF-8 text"]),
])
def test_csv_errors(tmp_path, text, parts):
    p = tmp_path / "s.csv"
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(BrdfError) as e:
        bio.read_csv(p)
    assert str(e.value).startswith(str(p))
    for part in parts:
        assert part in str(e.value)


def test_csv_in_radians(tmp_path):
    p = _csv(tmp_path, HEAD + "0.5,0,0.5,3.141592653589793,0.3\n")
    s = bio.read_csv(p, radians=True)
    np.testing.assert_allclose(s.wi + s.wo * [[-1, -1, 1]], 2 * s.wi, atol=1e-15)  # mirror pair
    with pytest.raises(BrdfError, match=r"line 2, column 'theta_i': theta 30 is out of range.*looks like degrees"):
        bio.read_csv(_csv(tmp_path, HEAD + "30,0,0.5,3,0.3\n"), radians=True)
    with pytest.raises(BrdfError, match=r"line 2, column 'theta_o': theta 2 radians is below the horizon"):
        bio.read_csv(_csv(tmp_path, HEAD + "0.5,0,2,3,0.3\n"), radians=True)


def test_csv_comments_blank_lines_crlf_and_channels(tmp_path):
    text = ("# measured on a bench\r\n\r\ntheta_i, phi_i, theta_o, phi_o, r, g, b, sigma\r\n"
            "0,0,0,0,0.1,0.2,0.3,0.01\r\n# a comment between rows\r\n\r\n"
            "60,90,30,-90,0.4,0.5,0.6,0.02\r\n")
    s = bio.read_csv(_csv(tmp_path, text))
    assert s.channels == ("r", "g", "b") and s.n == 2
    np.testing.assert_array_equal(s.values, [[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]])
    np.testing.assert_array_equal(s.sigma, [[0.01] * 3, [0.02] * 3])  # one 'sigma' column serves every channel
    np.testing.assert_allclose(s.wi[1], [0, math.sin(math.pi / 3), 0.5], atol=1e-15)  # phi from the tangent x
    np.testing.assert_allclose(s.wo[1], [0, -0.5, math.cos(math.pi / 6)], atol=1e-15)
    assert s.mask.all() and s.provenance["format"] == "csv"


def test_negative_values_warn_with_count(tmp_path):
    p = _csv(tmp_path, HEAD + "10,0,20,180,-0.001\n10,0,30,180,0.2\n10,0,40,180,-0.002\n")
    with pytest.warns(bio.NegativeValuesWarning, match=r"s\.csv: 2 negative values"):
        s = bio.read_csv(p)
    assert s.values[0, 0] == -0.001 and s.mask.all()


def _random_set(rng, n, channels=("r", "g", "b"), sigma=True):
    ti, to = rng.uniform(0, 1.5, n), rng.uniform(0, 1.5, n)
    pi_, po = rng.uniform(-math.pi, math.pi, n), rng.uniform(-math.pi, math.pi, n)
    c = len(channels)
    return SampleSet.from_angles(ti, pi_, to, po, rng.uniform(0, 2, (n, c)),
                                 sigma=rng.uniform(0.01, 0.1, (n, c)) if sigma else None, channels=channels)


def test_csv_round_trip_with_sigma_columns(tmp_path):
    s = _random_set(np.random.default_rng(1), 50)
    p = tmp_path / "rt.csv"
    assert bio.write_csv(p, s, digits=17, comments=["a note"]) == 50
    lines = p.read_text().splitlines()
    assert lines[0] == "# a note"
    assert lines[1] == "theta_i,phi_i,theta_o,phi_o,r,g,b,sigma_r,sigma_g,sigma_b"
    back = bio.read_csv(p)
    assert back.channels == s.channels
    np.testing.assert_array_equal(back.values, s.values)
    np.testing.assert_array_equal(back.sigma, s.sigma)
    np.testing.assert_allclose(back.wi, s.wi, atol=1e-15)
    np.testing.assert_allclose(back.wo, s.wo, atol=1e-15)
    bio.write_csv(p, s, radians=True)  # 9 digits, radians
    np.testing.assert_allclose(bio.read_csv(p, radians=True).values, s.values, rtol=1e-8)


def test_write_csv_single_channel_and_masked_rows(tmp_path):
    s = _random_set(np.random.default_rng(2), 10, channels=("value",))
    s = SampleSet(s.wi, s.wo, s.values, sigma=s.sigma, mask=np.arange(10)[:, None] != 3)
    p = tmp_path / "one.csv"
    assert bio.write_csv(p, s) == 9
    text = p.read_text()
    assert "# 1 masked rows left out" in text and "theta_i,phi_i,theta_o,phi_o,value,sigma\n" in text
    assert bio.read_csv(p).n == 9
    with pytest.raises(BrdfError, match="channel name 'sigma2'"):
        bio.write_csv(p, SampleSet(s.wi, s.wo, s.values, channels=("sigma2",)))


def test_astm_sample_file():
    s = bio.load_samples(DATA / "sample.astm")
    assert s.channels == ("R", "G", "B") and s.n == 4
    assert s.provenance["format"] == "astm"
    assert s.provenance["header"]["SAMPLE_NAME"] == '"grey card"'
    assert s.provenance["header"]["NUM_POINTS"] == "4"
    np.testing.assert_array_equal(s.values[1], [0.5, 0.4, 0.3])
    np.testing.assert_allclose(s.wi[0], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(s.wo[0], [-0.5, 0, math.cos(math.pi / 6)], atol=1e-15)  # theta_s 30, phi_s 180
    np.testing.assert_allclose(s.wo[2], [0, -math.sin(math.pi / 12), math.cos(math.pi / 12)], atol=1e-15)


def test_astm_in_degrees(tmp_path):
    p = tmp_path / "deg.txt"
    p.write_text("NUM_POINTS 1\nVARS theta_i,phi_i,theta_s,phi_s,550nm\n30,0,30,180,0.2\n")
    with pytest.raises(BrdfError, match=r"deg\.txt, line 3, column 'theta_i'.*looks like degrees"):
        bio.load_samples(p)
    s = bio.load_samples(p, radians=False)
    assert s.channels == ("550nm",)
    np.testing.assert_allclose(s.wi[0], [0.5, 0, math.cos(math.pi / 6)], atol=1e-15)
    p.write_text("VARS theta_i,phi_i,theta_s,value\n")
    with pytest.raises(BrdfError, match=r"column 'phi_s' is missing"):
        bio.load_samples(p)


def test_load_samples_unknown_extension(tmp_path):
    with pytest.raises(BrdfError, match=r"x\.dat: unknown sample format '\.dat'"):
        bio.load_samples(tmp_path / "x.dat")


# --- MERL -------------------------------------------------------------------------
def _pair(theta_i, theta_o):
    """In the plane of incidence, y exactly 0: phi_d sits on the edge between bins 0 and 179, and a
    rounding error of either sign in y would pick one or the other (as in BRDFRead.cpp)."""
    t, o = math.radians(theta_i), math.radians(theta_o)
    return np.array([[math.sin(t), 0.0, math.cos(t)]]), np.array([[-math.sin(o), 0.0, math.cos(o)]])


def test_merl_index_hand_computed():
    # In the plane of incidence, h bisects: theta_i 50, theta_o 21 on the far side gives theta_h 14.5 deg,
    # theta_d 35.5 deg, phi_d 0.  i = floor(90 sqrt(14.5 / 90)) = floor(36.12) = 36, j = 35, k = 0.
    wi, wo = _pair(50, 21)
    theta_h, _, theta_d, phi_d = bio.half_diff(wi, wo)
    np.testing.assert_allclose(np.degrees([theta_h[0], theta_d[0]]), [14.5, 35.5], atol=1e-12)
    assert bio.merl_index(wi, wo)[0] == 0 + 180 * (35 + 90 * 36) == 589500
    # The mirror pair: theta_h 0, theta_d 30 (bin 30 on the edge, 29.999... or 30.000...), phi_d 0
    wi, wo = _pair(30.2, 30.2)
    assert bio.merl_index(wi, wo)[0] == 180 * 30
    # Out of the plane: phi_d 100 deg directly, and -80 deg (wi and wo swapped) folds onto it.
    wi, wo = bio.from_half_diff(math.radians(20), 0.7, math.radians(40.3), math.radians(100))
    assert bio.merl_index(wi[None], wo[None])[0] == 100 + 180 * (40 + 90 * 42)
    assert bio.merl_index(wo[None], wi[None])[0] == 100 + 180 * (40 + 90 * 42)


def test_half_diff_inverts():
    rng = np.random.default_rng(3)
    s = _random_set(rng, 200, sigma=False)
    wi, wo = bio.from_half_diff(*bio.half_diff(s.wi, s.wo))
    np.testing.assert_allclose(wi, s.wi, atol=1e-12)
    np.testing.assert_allclose(wo, s.wo, atol=1e-12)


def test_merl_grid_centres_and_weights():
    wi, wo = bio.merl_directions("centre")
    assert (bio.merl_index(wi, wo) == np.arange(bio.MERL_SIZE)).all()  # centres fall in their own bins
    w = bio.merl_weights()
    assert w.sum() == pytest.approx(8 * math.pi**2, rel=1e-12)
    above = (wi[:, 2] > 0) & (wo[:, 2] > 0)
    assert w[above].sum() == pytest.approx(4 * math.pi**2, rel=1e-3)  # the measure of H x H
    th, td, pd = bio.merl_angles([0, 1 + 180 * (1 + 90 * 1)], "edge")
    np.testing.assert_allclose([th[0], td[0], pd[0]], 0)
    np.testing.assert_allclose([th[1], td[1], pd[1]], [(1 / 90) ** 2 * math.pi / 2, math.pi / 180, math.pi / 180])
    with pytest.raises(BrdfError, match="positions 'middle'"):
        bio.merl_angles(0, "middle")


def test_merl_write_read_round_trip(tmp_path):
    rng = np.random.default_rng(4)
    table = rng.uniform(0, 3, (3, bio.MERL_SIZE))
    table[1, 17] = -1 * bio.MERL_SCALE[1]  # a missing green sample
    p = tmp_path / "m.binary"
    bio.write_merl(p, table)
    raw = p.read_bytes()
    assert len(raw) == bio.MERL_BYTES and np.frombuffer(raw[:12], "<i4").tolist() == [90, 90, 180]
    assert np.frombuffer(raw[12:20], "<f8")[0] == pytest.approx(table[0, 0] * 1500)  # stored unscaled
    s = bio.read_merl(p)
    assert s.channels == ("r", "g", "b") and s.n == bio.MERL_SIZE
    np.testing.assert_allclose(s.values, table.T, rtol=1e-15)
    assert not s.mask[17, 1] and s.mask[17, 0]
    above = (s.wi[:, 2] > 0) & (s.wo[:, 2] > 0)
    assert (s.mask[:, 0] == above).all()  # below-horizon bins are not fitted
    np.testing.assert_allclose(bio.merl_lookup(s, s.wi[:5], s.wo[:5]), table[:, :5].T, rtol=1e-15)
    q = tmp_path / "again.binary"
    bio.write_merl(q, s)  # a read set is written bin for bin
    np.testing.assert_allclose(bio.read_merl(q).values, s.values, rtol=1e-15)
    e = bio.read_merl(p, positions="edge")
    assert e.provenance["positions"] == "edge" and np.allclose(e.values, s.values)


def test_write_merl_bins_scattered_samples(tmp_path):
    wi, wo = _pair(50, 21)
    s = SampleSet(np.vstack([wi, wi]), np.vstack([wo, wo]), [[1.0, 2.0, 3.0], [3.0, 2.0, 1.0]])
    p = tmp_path / "b.binary"
    with pytest.raises(BrdfError, match="sample 51 shares its MERL bin|is not at a MERL bin's position"):
        bio.write_merl(p, s)  # it would not read back as it is
    assert not p.exists()
    bio.write_merl(p, s, binned=True)
    m = bio.read_merl(p)
    np.testing.assert_allclose(m.values[589500], [2, 2, 2], rtol=1e-15)  # the mean of the two
    assert m.mask.sum() == 3  # every other bin is missing
    with pytest.raises(BrdfError, match="MERL files hold 3 channels"):
        bio.write_merl(p, SampleSet(wi, wo, [[1.0, 2.0]]), binned=True)
    with pytest.raises(BrdfError, match="expected values shaped"):
        bio.write_merl(p, np.zeros((3, 10)))


def test_check_enough_samples():
    from brdffit.fitting import check_enough_samples

    s = _random_set(np.random.default_rng(5), 2, channels=("value",))
    assert check_enough_samples(s, brdffit.get_model("lambert")) == 2
    with pytest.raises(BrdfError, match=r"2 values \(2 samples x 1 channels\) are too few for the 3 parameters "
                                        r"of 'cook_torrance' \(need at least 4\)"):
        check_enough_samples(s, brdffit.get_model("cook_torrance"))
    with pytest.raises(BrdfError, match="too few for the 9 parameters of 'lambert'"):
        check_enough_samples(s, brdffit.get_model("lambert"), 9)


def test_cli_names_its_own_flags_in_hints(tmp_path):
    """The library suggests the option radians=True; the command line says --radians."""
    from conftest import run_cli

    r = run_cli("fit", BAD / "radians_in_degrees.csv", "--model", "lambert")
    assert r.returncode == 2 and "--radians" in r.stderr and "radians=True" not in r.stderr


# --- atomic writes ------------------------------------------------------------------
def test_atomic_write_leaves_nothing_on_error(tmp_path):
    p = tmp_path / "out.json"
    write_text(p, "old\n")
    with pytest.raises(RuntimeError):
        with atomic_write(p) as f:
            f.write("new")
            raise RuntimeError("disk on fire")
    assert p.read_text() == "old\n"
    assert sorted(os.listdir(tmp_path)) == ["out.json"]
    with atomic_path(tmp_path / "img.png") as tmp:
        assert tmp.suffix == ".png" and tmp.parent == tmp_path
        tmp.write_bytes(b"png")
    assert (tmp_path / "img.png").read_bytes() == b"png"
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(os.stat(tmp_path / "img.png").st_mode) == 0o666 & ~umask

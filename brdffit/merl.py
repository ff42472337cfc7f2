"""The MERL binary format: the half/difference grid of Matusik et al., read and written, with solid-angle weights.

Matusik, Pfister, Brand, McMillan 2003, "A data-driven reflectance model",
SIGGRAPH; laid out as the reference reader ``BRDFRead.cpp`` reads it: three
int32 (90, 90, 180), then three planes of 1,458,000 float64 (all R, then G,
then B), scaled by 1/1500, 1.15/1500, 1.66/1500.  The flat index is
``phi_d + 180 (theta_d + 90 theta_h)`` in the half/difference angles of
Rusinkiewicz 1998, "A new change of variables for efficient BRDF
representation", EGWR.  Negative values mark missing samples.
"""

from __future__ import annotations

import functools
import math
import os

import numpy as np

from .atomic import atomic_write
from .errors import BrdfError
from .samples import SampleSet

#: Bins of theta_h, theta_d, phi_d (phi_d over [0, pi): reciprocity folds the other half onto it).
MERL_SHAPE = (90, 90, 180)
MERL_SIZE = 90 * 90 * 180
#: Scale of the R, G, B planes (BRDFRead.cpp: RED_SCALE, GREEN_SCALE, BLUE_SCALE).
MERL_SCALE = np.array([1.0 / 1500.0, 1.15 / 1500.0, 1.66 / 1500.0])
MERL_BYTES = 12 + 3 * MERL_SIZE * 8
MERL_CHANNELS = ("r", "g", "b")
#: bin indices are rounded up by this much of a bin before flooring (see merl_bins)
EDGE = 1e-9


def half_diff(wi, wo):
    """Half and difference angles (theta_h, phi_h, theta_d, phi_d) of direction pairs (..., 3).

    Rusinkiewicz 1998: h = normalize(wi + wo); d is wi in the frame where h is
    the normal, d = rot_y(-theta_h) rot_z(-phi_h) wi (BRDFRead.cpp's
    ``std_coords_to_half_diff_coords``).  Polar angles use atan2, which stays
    accurate near the normal where acos does not.
    """
    wi, wo = np.asarray(wi, np.float64), np.asarray(wo, np.float64)
    h = wi + wo
    h = h / np.linalg.norm(h, axis=-1, keepdims=True)
    theta_h = np.arctan2(np.hypot(h[..., 0], h[..., 1]), h[..., 2])
    phi_h = np.arctan2(h[..., 1], h[..., 0])
    x, y, z = wi[..., 0], wi[..., 1], wi[..., 2]
    c, s = np.cos(phi_h), np.sin(phi_h)
    x, y = c * x + s * y, c * y - s * x  # rot_z(-phi_h)
    c, s = np.cos(theta_h), np.sin(theta_h)
    x, z = c * x - s * z, c * z + s * x  # rot_y(-theta_h)
    return theta_h, phi_h, np.arctan2(np.hypot(x, y), z), np.arctan2(y, x)


def from_half_diff(theta_h, phi_h, theta_d, phi_d):
    """Directions (wi, wo), each (..., 3), from half and difference angles: the inverse of :func:`half_diff`.

    wo is d turned by pi about h: its difference azimuth is phi_d + pi.
    """
    theta_h, phi_h, theta_d, phi_d = np.broadcast_arrays(*(np.asarray(a, np.float64) for a in
                                                           (theta_h, phi_h, theta_d, phi_d)))
    st = np.sin(theta_d)
    dx, dy, dz = st * np.cos(phi_d), st * np.sin(phi_d), np.cos(theta_d)
    ch, sh, cp, sp = np.cos(theta_h), np.sin(theta_h), np.cos(phi_h), np.sin(phi_h)

    def world(x, y, z):
        x, z = ch * x + sh * z, ch * z - sh * x  # rot_y(theta_h)
        return np.stack([cp * x - sp * y, sp * x + cp * y, z], axis=-1)  # rot_z(phi_h)

    return world(dx, dy, dz), world(-dx, -dy, dz)


def merl_bins(theta_h, theta_d, phi_d):
    """Bin indices (i_theta_h, i_theta_d, i_phi_d) of half/difference angles, as BRDFRead.cpp computes them.

    theta_h is warped, i = floor(sqrt(theta_h / (pi/2) * 90 * 90)) = floor(90 sqrt(2 theta_h / pi)),
    which puts more bins near the specular peak; theta_d and phi_d are linear;
    phi_d is taken over [0, pi), adding pi when negative.  Indices are clamped.
    """
    theta_h, theta_d, phi_d = (np.asarray(a, np.float64) for a in (theta_h, theta_d, phi_d))
    # + EDGE: a position on a bin's lower edge (the "edge" convention) computes a hair below the whole
    # number in floating point, and must fall in its own bin, not the one below
    i = np.floor(np.sqrt(np.maximum(theta_h, 0.0) / (math.pi / 2.0) * 90 * 90) + EDGE).astype(np.int64)
    j = np.floor(theta_d / (math.pi * 0.5) * 90 + EDGE).astype(np.int64)
    k = np.floor(np.where(phi_d < 0.0, phi_d + math.pi, phi_d) / math.pi * 360 / 2 + EDGE).astype(np.int64)
    return np.clip(i, 0, 89), np.clip(j, 0, 89), np.clip(k, 0, 179)


def merl_index(wi, wo) -> np.ndarray:
    """Flat MERL index, phi_d + 180 (theta_d + 90 theta_h), of direction pairs (``lookup_brdf_val``)."""
    theta_h, _, theta_d, phi_d = half_diff(wi, wo)
    i, j, k = merl_bins(theta_h, theta_d, phi_d)
    return k + 180 * (j + 90 * i)


def merl_angles(index=None, positions: str = "centre"):
    """(theta_h, theta_d, phi_d) in radians of flat MERL bins (all bins when ``index`` is None).

    ``positions="centre"`` places a sample at the middle of its bin in index
    space (theta_h = ((i + 1/2) / 90)^2 pi/2, theta_d = (j + 1/2) pi/180,
    phi_d = (k + 1/2) pi/180); ``"edge"`` at its lower edge (i, j, k for
    i + 1/2, j + 1/2, k + 1/2).  Readers in the field disagree, and the choice
    biases a fit by half a bin; centres map back to their own bins.
    """
    if positions not in ("centre", "edge"):
        raise BrdfError(f"MERL positions '{positions}': expected 'centre' or 'edge'")
    index = np.arange(MERL_SIZE) if index is None else np.asarray(index)
    i, j, k = np.unravel_index(index, MERL_SHAPE)
    off = 0.5 if positions == "centre" else 0.0
    return ((i + off) / 90.0) ** 2 * (math.pi / 2), (j + off) * (math.pi / 180), (k + off) * (math.pi / 180)


@functools.lru_cache(maxsize=2)
def _merl_grid(positions: str):
    theta_h, theta_d, phi_d = merl_angles(None, positions)
    wi, wo = from_half_diff(theta_h, 0.0, theta_d, phi_d)
    for a in (wi, wo):
        a.setflags(write=False)
    return wi, wo


def merl_directions(positions: str = "centre") -> tuple[np.ndarray, np.ndarray]:
    """(wi, wo), each (1458000, 3), of every MERL bin in flat order, with phi_h = 0.

    Many bins lie below the horizon (their wi or wo has z <= 0).
    """
    wi, wo = _merl_grid(positions)
    return wi.copy(), wo.copy()


@functools.lru_cache(maxsize=1)
def _merl_weights() -> np.ndarray:
    e = np.arange(91) / 90.0
    th = e**2 * (math.pi / 2)  # theta_h bin edges
    td = np.arange(91) * (math.pi / 180)  # theta_d bin edges
    wh = np.cos(th[:-1]) - np.cos(th[1:])  # integral of sin(theta_h)
    wd = 0.5 * (np.sin(td[1:]) ** 2 - np.sin(td[:-1]) ** 2)  # integral of cos(theta_d) sin(theta_d)
    # 4 cos(theta_d) dw_h dw_d = dw_i dw_o; phi_h integrates to 2 pi; each phi_d bin also holds phi_d + pi.
    w = 4.0 * (2 * math.pi) * (2 * math.pi / 180) * wh[:, None, None] * wd[None, :, None] * np.ones(180)
    w = w.reshape(MERL_SIZE)
    w.setflags(write=False)
    return w


def merl_weights() -> np.ndarray:
    """Solid-angle density weights of the MERL grid: the measure of (wi, wo) pairs each bin stands for.

    Exact integrals over each bin of dw_i dw_o = 4 cos(theta_d) dw_h dw_d
    (Rusinkiewicz 1998), in sr^2, the same for centre and edge positions.  They
    sum to 8 pi^2 over the grid and to about (2 pi)^2 over the bins above the
    horizon.  Weighting residuals by them turns a sum over bins into an
    integral over directions: the warped theta_h grid does not over-count the
    specular peak.
    """
    return _merl_weights().copy()


def merl_lookup(table, wi, wo) -> np.ndarray:
    """Values (n, 3) of a MERL table at direction pairs: ``lookup_brdf_val`` without interpolation.

    ``table`` is a (3, 1458000) array of values in 1/sr, or a set read by :func:`read_merl`.
    """
    if isinstance(table, SampleSet):
        table = table.values.T
    return np.asarray(table).reshape(3, MERL_SIZE)[:, merl_index(wi, wo)].T


def read_merl(path, positions: str = "centre") -> SampleSet:
    """Read a MERL ``.binary`` file: every bin, in flat order, as one sample with channels r, g, b.

    Follows BRDFRead.cpp: header (90, 90, 180), planes R, G, B of float64
    scaled by :data:`MERL_SCALE`.  Directions are the bins' ``positions``
    (see :func:`merl_angles`), with phi_h = 0.  The mask is False where a value
    is negative (a missing sample) and where a bin's position lies below the
    horizon; ``weights`` are :func:`merl_weights`.
    """
    name = os.fspath(path)
    merl_angles(0, positions)  # validates positions
    size = os.path.getsize(path)
    expected = f"expected {MERL_BYTES} (a 12-byte header, then 3 x {MERL_SIZE} float64)"
    with open(path, "rb") as f:
        head = f.read(12)
        if len(head) == 12:
            dims = tuple(int(d) for d in np.frombuffer(head, "<i4"))
            if dims != MERL_SHAPE:
                raise BrdfError(f"{name}: header says {dims[0]} x {dims[1]} x {dims[2]} bins, expected 90 x 90 x 180 "
                                "(theta_h, theta_d, phi_d of a MERL file)")
        if size != MERL_BYTES:
            raise BrdfError(f"{name}: {size} bytes, {expected}")
        raw = np.fromfile(f, "<f8", count=3 * MERL_SIZE).reshape(3, MERL_SIZE)
    bad = ~np.isfinite(raw)
    if bad.any():
        c, n = divmod(int(np.flatnonzero(bad)[0]), MERL_SIZE)
        i, j, k = np.unravel_index(n, MERL_SHAPE)
        raise BrdfError(f"{name}: channel {MERL_CHANNELS[c]}, bin {n} (theta_h {i}, theta_d {j}, phi_d {k}): "
                        f"{raw[c, n]} is not a finite number")
    values = np.ascontiguousarray((raw * MERL_SCALE[:, None]).T)
    wi, wo = _merl_grid(positions)
    above = (wi[:, 2] > 0) & (wo[:, 2] > 0)
    return SampleSet(wi.copy(), wo.copy(), values, channels=MERL_CHANNELS, mask=(values >= 0) & above[:, None],
                     weights=_merl_weights().copy(),
                     provenance={"file": name, "format": "merl", "positions": positions, "layout": "merl-grid"})


def _merl_table(samples: SampleSet, binned: bool) -> np.ndarray:
    """(3, 1458000) values in 1/sr for :func:`write_merl`; missing bins are -scale (stored -1)."""
    if samples.n_channels != 3 and not (binned and samples.n_channels == 1):
        raise BrdfError(f"write_merl: MERL files hold 3 channels (r, g, b), the samples have {samples.n_channels}"
                        + ("" if samples.n_channels != 1 else " (binned=True writes it to all three)"))
    values = np.broadcast_to(samples.values, (samples.n, 3))
    mask = np.broadcast_to(samples.mask, (samples.n, 3))
    missing = -MERL_SCALE[:, None]
    if samples.provenance.get("layout") == "merl-grid" and samples.n == MERL_SIZE:
        # Row k is bin k.  Masked bins above the horizon become missing; those below keep their
        # stored value, so that a file read and written again is unchanged.
        above = (samples.wi[:, 2] > 0) & (samples.wo[:, 2] > 0)
        return np.where(~mask.T & above, missing, values.T)
    idx = merl_index(samples.wi, samples.wo)
    if not binned:
        _check_on_grid(samples, idx)
    table = np.empty((3, MERL_SIZE))
    for c in range(3):
        m = mask[:, c]
        count = np.bincount(idx[m], minlength=MERL_SIZE)
        total = np.bincount(idx[m], weights=values[m, c], minlength=MERL_SIZE)
        table[c] = np.where(count > 0, total / np.maximum(count, 1), missing[c])
    return table


def _check_on_grid(samples: SampleSet, idx: np.ndarray) -> None:
    """Refuse samples that a MERL file cannot give back as they are: each must sit at its bin's centre or
    lower edge (phi_h = 0, as :func:`read_merl` places it), one sample a bin."""
    firsts = []
    for positions in ("centre", "edge"):
        wi, wo = _merl_grid(positions)
        bad = ~(np.all(np.abs(samples.wi - wi[idx]) < 1e-9, axis=1) & np.all(np.abs(samples.wo - wo[idx]) < 1e-9,
                                                                               axis=1))
        if not bad.any():
            break
        firsts.append(int(np.argmax(bad)))
    else:
        raise BrdfError(f"write_merl: sample {min(firsts) + 1} is not at a MERL bin's position (MERL keeps values on "
                        "its own 90 x 90 x 180 grid, and reading it back would move the samples): write CSV to keep "
                        "them, or bin them (binned=True)")
    _, first, counts = np.unique(idx, return_index=True, return_counts=True)
    if (counts > 1).any():
        k = int(first[counts > 1].min())
        raise BrdfError(f"write_merl: sample {k + 1} shares its MERL bin with another (a bin holds one value): "
                        "write CSV to keep both, or average them (binned=True)")


def write_merl(path, data, binned: bool = False) -> None:
    """Write a MERL ``.binary`` file, atomically.

    ``data`` is an array of values in 1/sr, shaped (3, 1458000) or
    (3, 90, 90, 180) (negative entries mark missing bins), or a
    :class:`SampleSet` with 3 channels.  A set from :func:`read_merl` is written
    bin for bin; any other set must read back as it is: every sample at its
    bin's centre or lower edge with phi_h = 0, one a bin (a BrdfError says which
    sample is not).  With ``binned`` any set is binned with :func:`merl_index`,
    averaging the unmasked samples that share a bin (a 1-channel set written to
    all three); bins without samples are written as missing (-1 before scaling).
    """
    if isinstance(data, SampleSet):
        table = _merl_table(data, binned)
    else:
        table = np.asarray(data, np.float64)
        if table.shape not in ((3, MERL_SIZE), (3, *MERL_SHAPE)):
            raise BrdfError(f"write_merl: expected values shaped (3, {MERL_SIZE}) or (3, 90, 90, 180), "
                            f"got {table.shape}")
        table = table.reshape(3, MERL_SIZE)
    if not np.all(np.isfinite(table)):
        raise BrdfError("write_merl: the values are not all finite")
    stored = (table / MERL_SCALE[:, None]).astype("<f8")
    with atomic_write(path, "wb") as f:
        f.write(np.array(MERL_SHAPE, "<i4").tobytes())
        f.write(stored.tobytes())

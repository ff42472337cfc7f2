"""A synthetic gonioreflectometer: sample a model as a real instrument would, with its errors.

``generate(model, params, geometry, seed, noise)`` returns a
:class:`~brdffit.samples.SampleSet` and a truth dict (model, parameters,
geometry, noise settings, seed, version).  The model is evaluated by
``Model.eval``, the one implementation the fitter uses too.  All randomness
comes from ``numpy.random.default_rng(seed)``: the same call gives the same
samples, and :func:`write_generated` the same bytes.

Geometries (``GEOMETRIES``), all angles in degrees, phi from the tangent x:

``inplane``
    The detector swept through the plane of incidence (light at phi = 0): for
    each incidence angle, theta_o from -theta_o_max to +theta_o_max, negative
    on the light's side (phi_o = 0), positive on the specular side (phi_o = 180).
``gonio``
    A grid of incidence angles (and sample rotations phi_i) times a
    full-hemisphere detector grid of rings theta_o and azimuths phi_o.
``hemisphere``
    ``n`` pairs, each direction uniform in solid angle over the hemisphere.
``merl``
    The bins of the MERL half/difference grid above the horizon
    (:mod:`brdffit.io`), every ``subsample``-th bin along each axis, with
    solid-angle weights; ``rotate`` draws phi_h uniformly, which an isotropic
    sample does not notice but which shows an anisotropic model both tangents.

The noise model (:class:`Instrument`) is documented on the class.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import math
import os
import re
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from . import io as bio
from .atomic import atomic_paths, write_text
from .errors import BrdfError
from .models import Model, as_param_arrays, check_channel_counts, get_model
from .angles import to_dirs
from .params import params_to_json, parse_assignments
from .samples import SampleSet


# --- geometries ----------------------------------------------------------------
def _dirs(theta_deg, phi_deg) -> np.ndarray:
    return to_dirs(np.radians(theta_deg), np.radians(phi_deg))


def _grid_size(step, stop, what, start=0.0) -> int:
    """How many points :func:`_grid` makes, counted without making them (a step of 1e-9 degrees asks for 10^11)."""
    if not (step > 0 and math.isfinite(step)):
        raise BrdfError(f"geometry option {what}_step = {step}: must be positive")
    if not 0 <= stop < 90:
        raise BrdfError(f"geometry option {what}_max = {stop}: must lie in [0, 90) degrees")
    return int(math.floor((stop - start) / step + 1e-9)) + 1


def _grid(step, stop, what, start=0.0) -> np.ndarray:
    """start, start + step, ... up to stop (inclusive)."""
    return start + step * np.arange(_grid_size(step, stop, what, start))


def _azimuth_count(step, what) -> int:
    if not (0 < step <= 360):
        raise BrdfError(f"geometry option {what}_step = {step}: must lie in (0, 360] degrees")
    return int(math.ceil(360.0 / step - 1e-9))


def _azimuths(step, what) -> np.ndarray:
    return step * np.arange(_azimuth_count(step, what))


def inplane(rng=None, *, theta_i_step=15.0, theta_i_max=75.0, theta_o_step=2.5, theta_o_max=85.0):
    """Detector in the plane of incidence; see the module docstring."""
    ti = _grid(theta_i_step, theta_i_max, "theta_i")
    to = _grid(theta_o_step, theta_o_max, "theta_o")
    signed = np.concatenate([-to[:0:-1], to])  # -max .. 0 .. +max
    t_i, s = np.meshgrid(ti, signed, indexing="ij")
    return _dirs(t_i.ravel(), 0.0), _dirs(np.abs(s).ravel(), np.where(s.ravel() > 0, 180.0, 0.0))


def gonio(rng=None, *, theta_i_step=15.0, theta_i_max=75.0, phi_i_step=0.0, theta_o_step=5.0, theta_o_max=85.0,
          phi_o_step=15.0):
    """Incidence grid (theta_i, and phi_i when ``phi_i_step`` > 0) times a hemisphere detector grid."""
    ti = _grid(theta_i_step, theta_i_max, "theta_i")
    pi_ = np.zeros(1) if phi_i_step == 0 else _azimuths(phi_i_step, "phi_i")
    to = _grid(theta_o_step, theta_o_max, "theta_o")
    po = _azimuths(phi_o_step, "phi_o")
    # At normal incidence, turning the sample only permutes the detector grid: measure it once.
    inc = [(t, p) for t in ti for p in (pi_ if t > 0 else pi_[:1])]
    det = [(0.0, 0.0)] + [(t, p) for t in to if t > 0 for p in po]
    inc, det = np.array(inc), np.array(det)
    wi = _dirs(np.repeat(inc[:, 0], len(det)), np.repeat(inc[:, 1], len(det)))
    wo = _dirs(np.tile(det[:, 0], len(inc)), np.tile(det[:, 1], len(inc)))
    return wi, wo


def hemisphere(rng, *, n=2000):
    """``n`` pairs, uniform in solid angle: cos(theta) uniform in (0, 1], phi uniform."""
    if not (isinstance(n, (int, np.integer)) and n > 0):
        raise BrdfError(f"geometry option n = {n}: must be a positive whole number")
    u = rng.random((4, n))
    def d(a, b):
        z = 1.0 - a
        r = np.sqrt(np.maximum(1.0 - z * z, 0.0))
        return np.stack([r * np.cos(2 * math.pi * b), r * np.sin(2 * math.pi * b), z], axis=-1)

    return d(u[0], u[1]), d(u[2], u[3])


def merl(rng=None, *, subsample=1, positions="centre", rotate=False):
    """MERL grid bins above the horizon, every ``subsample``-th along each axis; phi_h random if ``rotate``."""
    if not (isinstance(subsample, (int, np.integer)) and 1 <= subsample <= 90):
        raise BrdfError(f"geometry option subsample = {subsample}: must be a whole number in [1, 90]")
    i, j, k = np.meshgrid(*(np.arange(0, n, subsample) for n in bio.MERL_SHAPE), indexing="ij")
    index = np.ravel_multi_index((i.ravel(), j.ravel(), k.ravel()), bio.MERL_SHAPE)
    theta_h, theta_d, phi_d = bio.merl_angles(index, positions)
    phi_h = rng.uniform(0, 2 * math.pi, len(index)) if rotate else 0.0
    wi, wo = bio.from_half_diff(theta_h, phi_h, theta_d, phi_d)
    above = (wi[:, 2] > 0) & (wo[:, 2] > 0)
    return wi[above], wo[above]


GEOMETRIES = {"inplane": inplane, "gonio": gonio, "hemisphere": hemisphere, "merl": merl}


def sample_count(geometry: str, opts: Mapping) -> int:
    """How many pairs ``geometry`` with ``opts`` makes, at most: known before any is made.

    0 where an option is invalid: the geometry itself then says what is wrong.
    """
    try:
        return _count(geometry, opts)
    except (BrdfError, ValueError, TypeError, KeyError):
        return 0


def _count(geometry: str, opts: Mapping) -> int:
    if geometry == "hemisphere":
        return int(opts["n"])
    if geometry == "merl":
        return int(np.prod([len(range(0, n, opts["subsample"])) for n in bio.MERL_SHAPE]))
    ti = _grid_size(opts["theta_i_step"], opts["theta_i_max"], "theta_i")
    to = _grid_size(opts["theta_o_step"], opts["theta_o_max"], "theta_o")
    if geometry == "inplane":
        return ti * (2 * to - 1)
    n_phi_i = 1 if opts["phi_i_step"] == 0 else _azimuth_count(opts["phi_i_step"], "phi_i")
    return ti * n_phi_i * (1 + to * _azimuth_count(opts["phi_o_step"], "phi_o"))


def geometry_options(geometry: str, options: Mapping) -> dict:
    """The geometry's options: its defaults updated by ``options``, whose names are checked."""
    if geometry not in GEOMETRIES:
        raise BrdfError(f"unknown geometry '{geometry}' (known: {', '.join(GEOMETRIES)})")
    sig = inspect.signature(GEOMETRIES[geometry])
    defaults = {k: p.default for k, p in sig.parameters.items() if p.kind is p.KEYWORD_ONLY}
    for k in options:
        if k not in defaults:
            raise BrdfError(f"geometry '{geometry}' takes no option '{k}' (takes: {', '.join(defaults)})")
    return {**defaults, **options}


# --- the instrument ------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Instrument:
    """Instrument effects; each is off by default.

    A sample of noise-free value f (1/sr) at its nominal directions is read as

        y = f_j (1 + gain z1) + floor z2 + sqrt(shot f_j) z3,   z ~ N(0, 1),

    where f_j is the value at the directions after angular jitter (each arm
    turned by a 2D Gaussian of ``jitter`` degrees per axis).  Its sigma is

        sigma^2 = (gain f)^2 + floor^2 + shot max(f, 0) + sum_k (f(w + j t_k) - f(w - j t_k))^2 / 4,

    the last term the jitter propagated to first order by central differences
    of step j along the two tangents t_k of each arm.  Without jitter,
    (y - f) / sigma is standard normal.  Shot noise is Gaussian with the
    Poisson variance: ``shot`` is the value of one photon count.

    Then a fraction ``outliers`` of the samples (all channels of a row) is
    multiplied by a factor 2 to 10 or 1/10 to 1/2 (log-uniform), readings above
    ``saturation`` are clipped to it, and pairs within ``blind_cone`` degrees
    of retro-reflection (wi = wo, where source and detector block each
    other) are not measured at all.  Outliers and saturated samples keep the
    sigma of the noise model: the instrument does not know them.
    """

    gain: float = 0.0  #: relative standard deviation of the gain
    floor: float = 0.0  #: additive noise standard deviation, 1/sr
    shot: float = 0.0  #: shot-noise variance per unit value, 1/sr
    jitter: float = 0.0  #: angular jitter of each arm, degrees (per axis)
    blind_cone: float = 0.0  #: half-angle of the blind cone about retro-reflection, degrees
    saturation: float = math.inf  #: detector saturation, 1/sr
    outliers: float = 0.0  #: fraction of outlier samples

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or math.isnan(v) or v < 0 or (math.isinf(v) and f.name != "saturation"):
                raise BrdfError(f"noise setting {f.name} = {v}: must be a finite number >= 0")
        if self.saturation <= 0:
            raise BrdfError(f"noise setting saturation = {self.saturation}: must be positive")
        if self.outliers >= 1:
            raise BrdfError(f"noise setting outliers = {self.outliers}: a fraction in [0, 1)")
        if self.jitter > 10 or self.blind_cone >= 90:
            raise BrdfError("noise settings: jitter must be at most 10 degrees and blind_cone below 90")

    @property
    def noisy(self) -> bool:
        """Whether any effect gives the samples a sigma."""
        return any(v > 0 for v in (self.gain, self.floor, self.shot, self.jitter))

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["saturation"] = None if math.isinf(self.saturation) else self.saturation
        return d


# --- generation ------------------------------------------------------------------
def _tangents(w):
    a = np.where(np.abs(w[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    t1 = np.cross(w, a)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    return t1, np.cross(w, t1)


def _turn(w, t1, t2, a, b):
    """w turned by the small rotation (a, b) radians along its tangents (exact great-circle step)."""
    r = np.hypot(a, b)[:, None]
    return w * np.cos(r) + (a[:, None] * t1 + b[:, None] * t2) * np.sinc(r / math.pi)


def _jitter_variance(f_at, wi, wo, j):
    """First-order variance of f from jitter j (radians) of each arm along its two tangents:
    the sum over the four axes of (f(w + j t) - f(w - j t))^2 / 4."""
    ti, to = _tangents(wi), _tangents(wo)
    var = 0.0
    for a, b in ((np.full(len(wi), j), np.zeros(len(wi))), (np.zeros(len(wi)), np.full(len(wi), j))):
        var = var + 0.25 * (f_at(_turn(wi, *ti, a, b), wo) - f_at(_turn(wi, *ti, -a, -b), wo)) ** 2
        var = var + 0.25 * (f_at(wi, _turn(wo, *to, a, b)) - f_at(wi, _turn(wo, *to, -a, -b))) ** 2
    return var


_CHANNEL = re.compile(r"[A-Za-z0-9_.+-]+")


def _channel_names(params, model, channels):
    lens = {np.size(params[s.name]) for s in model.params if s.per_channel} - {1}
    if len(lens) > 1:
        raise BrdfError(f"per-channel parameters have different channel counts: {sorted(lens)}")
    n = len(channels) if channels else (lens.pop() if lens else 1)
    check_channel_counts({s.name: params[s.name] for s in model.params if s.per_channel}, n)
    if channels:
        names = tuple(channels)
        bad = [c for c in names if c in bio.ANGLES or c.startswith("sigma") or not _CHANNEL.fullmatch(c)]
        if bad or len(set(names)) != len(names):
            raise BrdfError(f"channel names {', '.join(names)}: need distinct plain names (such as r,g,b or 450nm)")
        return names
    return ("value",) if n == 1 else ("r", "g", "b") if n == 3 else tuple(f"c{i}" for i in range(n))


def generate(model: Model | str, params: Mapping | Sequence[str] = (), geometry: str = "gonio", seed: int = 0,
             noise: Instrument | None = None, *, channels: Sequence[str] | None = None, max_memory=None,
             **options):
    """Sample ``model`` with ``params`` on ``geometry`` through the instrument ``noise``.

    ``params``: a dict, or ``NAME=VALUE`` strings as on the command line;
    missing parameters take their defaults, names and bounds are checked.
    Per-channel parameters with C values give C channels, named r, g, b for
    three, ``value`` for one, c0, c1... otherwise, or ``channels``.
    ``options`` are the geometry's (see its function).

    Returns ``(samples, truth)``: samples with sigma (None when the instrument
    is noise-free) and, for the merl geometry, solid-angle weights; truth a
    JSON-ready dict.  ``truth["effects"]`` lists the rows made outliers or
    saturated and how many pairs the blind cone removed.  The memory the
    samples need is estimated before any is made (:mod:`brdffit.resources`);
    ``max_memory`` (bytes or ``"4G"``) caps it below what the machine has free.
    """
    from . import __version__
    from .resources import check, generate_bytes

    model = get_model(model)
    if isinstance(params, Mapping):
        params = {**{s.name: np.asarray(s.default) for s in model.params}, **as_param_arrays(model, params)}
    else:
        params = parse_assignments(model, list(params))
    if not (isinstance(seed, (int, np.integer)) and seed >= 0):
        raise BrdfError(f"seed {seed}: must be a whole number >= 0")
    noise = noise or Instrument()
    names = _channel_names(params, model, channels)
    n_ch = len(names)
    opts = geometry_options(geometry, options)
    n_pairs = sample_count(geometry, opts)
    check(generate_bytes(n_pairs, n_ch), f"{n_pairs:,} samples x {n_ch} channels", "n" if geometry == "hemisphere"
          else None, max_memory)
    p = {s.name: (np.broadcast_to(params[s.name], (n_ch,)) if s.per_channel else params[s.name]) for s in model.params}

    rng = np.random.default_rng(seed)
    wi, wo = GEOMETRIES[geometry](rng, **opts)
    removed = 0
    if noise.blind_cone > 0:
        keep = np.sum(wi * wo, axis=1) < math.cos(math.radians(noise.blind_cone))
        removed = int(len(keep) - keep.sum())
        wi, wo = wi[keep], wo[keep]
    if len(wi) == 0:
        raise BrdfError(f"geometry '{geometry}' with these options gives no samples")

    def f_at(a, b):
        return np.asarray(model.eval(p, a, b), np.float64).reshape(len(a), n_ch)

    f = f_at(wi, wo)
    with np.errstate(over="ignore", invalid="ignore"):  # checked below: values and sigmas must be finite
        var = (noise.gain * f) ** 2 + np.float64(noise.floor) ** 2 + noise.shot * np.maximum(f, 0.0)
    f_meas = f
    if noise.jitter > 0:
        j = math.radians(noise.jitter)
        a = rng.standard_normal((4, len(wi))) * j
        f_meas = f_at(_turn(wi, *_tangents(wi), a[0], a[1]), _turn(wo, *_tangents(wo), a[2], a[3]))
        var = var + _jitter_variance(f_at, wi, wo, j)
    z = rng.standard_normal((3, *f.shape))
    with np.errstate(over="ignore", invalid="ignore"):
        y = f_meas * (1.0 + noise.gain * z[0]) + noise.floor * z[1] + np.sqrt(noise.shot * np.maximum(f_meas, 0.0)) * z[2]

    outlier_rows = np.zeros(0, np.int64)
    if noise.outliers > 0:
        outlier_rows = np.sort(rng.choice(len(y), size=int(round(noise.outliers * len(y))), replace=False))
        sign = rng.choice([-1.0, 1.0], size=len(outlier_rows))
        y[outlier_rows] *= (10.0 ** (sign * rng.uniform(0.3, 1.0, len(outlier_rows))))[:, None]
    saturated = np.flatnonzero((y > noise.saturation).any(axis=1))
    y = np.minimum(y, noise.saturation)

    with np.errstate(over="ignore", invalid="ignore"):
        sigma = np.sqrt(var) if noise.noisy else None
    if not (np.all(np.isfinite(y)) and (sigma is None or np.all(np.isfinite(sigma)))):
        # the file would hold values or sigmas that no reader accepts (gain 1e300: sigma^2 overflows)
        settings = ", ".join(f"{k} {v:g}" for k, v in noise.to_json().items() if isinstance(v, (int, float)) and v)
        raise BrdfError(f"the noise settings ({settings}) make values or sigmas that are not finite numbers")
    if noise.noisy:
        zero = int(np.count_nonzero(sigma == 0))
        if zero:
            raise BrdfError(f"the noise model gives sigma 0 at {zero} sample values (where the BRDF is flat or 0): "
                            "add a noise floor (floor > 0)")
    weights = bio.merl_weights()[bio.merl_index(wi, wo)] if geometry == "merl" else None
    truth = {
        "model": model.name,
        "params": params_to_json(model, params, n_ch),
        "channels": list(names),
        "geometry": {"name": geometry, **opts},
        "noise": noise.to_json(),
        "seed": int(seed),
        "n_samples": len(y),
        "effects": {"blind_cone_removed": removed, "outlier_rows": outlier_rows.tolist(),
                    "saturated_rows": saturated.tolist()},
        "version": __version__,
    }
    samples = SampleSet(wi, wo, y, sigma=sigma, channels=names, weights=weights,
                        provenance={"format": "synthetic", "model": model.name, "geometry": geometry,
                                    "seed": int(seed)})
    return samples, truth


def to_json(obj, indent: str = "") -> str:
    """JSON with one key per line and every list on one line (row lists stay short to read)."""
    if isinstance(obj, Mapping) and obj:
        inner = indent + "  "
        items = [f"{inner}{json.dumps(str(k))}: {to_json(v, inner)}" for k, v in obj.items()]
        return "{\n" + ",\n".join(items) + "\n" + indent + "}"
    return json.dumps(obj)


def truth_path(path) -> Path:
    """FILE.csv -> FILE.truth.json."""
    path = Path(path)
    return path.with_name(path.stem + ".truth.json")


def write_generated(path, samples: SampleSet, truth: Mapping, digits: int = 9) -> tuple[Path, Path]:
    """Write the samples (``.csv``, or MERL ``.binary``) and ``FILE.truth.json``, each atomically.

    Both are checked and formatted before either is written.
    """
    path = Path(path)
    kind = path.suffix.lower()
    if kind not in (".csv", ".binary"):
        raise BrdfError(f"{os.fspath(path)}: the output must end in .csv or .binary")
    if not path.parent.is_dir():
        raise BrdfError(f"{os.fspath(path)}: the folder '{path.parent}' does not exist")
    text = to_json(truth) + "\n"
    tpath = truth_path(path)
    with atomic_paths(path, tpath) as (tmp, ttmp):  # both or neither: a scan without its truth is no use
        if kind == ".csv":
            bio.write_csv(tmp, samples, digits=digits, comments=[
                f"brdffit generate: model {truth['model']}, geometry {truth['geometry']['name']}, "
                f"seed {truth['seed']}", "truth (parameters, geometry, noise): the .truth.json file of the same name"])
        else:
            bio.write_merl(tmp, samples)
        write_text(ttmp, text)
    return path, tpath

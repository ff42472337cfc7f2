"""The least-squares problem: padded struct-of-arrays data, the losses, residuals, and what a fit needs.

A fit minimises ``1/2 sum r^2`` over the flat parameter vector of a
:class:`~brdffit.params.Layout`, where ``r`` is the loss's residual of every
(sample, channel).  Everything the compiled functions are specialised on is in
:class:`Spec`; the data are a dict of arrays, padded with zero-weight rows to
one of a few sizes (:func:`bucket`) so that a new file rarely recompiles.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

import jax.numpy as jnp
from ..errors import BrdfError, OptionError
from ..models import Model, is_builtin
from ..params import Layout
from ..samples import SampleSet

LOSSES = {
    "wls": "weighted least squares, (f - y) / sigma (unweighted when the data have no sigma)",
    "cosine": "cosine-weighted error (f - y) cos(theta_i) / sigma (Ngan et al. 2005)",
    "log": "log error log(1 + f cos theta_i) - log(1 + y cos theta_i) (Low et al. 2012)",
    "cbrt": "cube-root error (f cos theta_i + 1e-3)^(1/3) - (y cos theta_i + 1e-3)^(1/3)",
    "huber": "Huber loss of the weighted residual (robust to outliers)",
    "cauchy": "Cauchy (Lorentzian) loss of the weighted residual (robust to gross outliers)",
}
#: losses whose residual is affine in the model's value (variable projection keeps them exact)
LINEAR_LOSSES = ("wls", "cosine")
#: losses whose residual depends on the scale (``d["scale"]``, :func:`default_loss_scale`)
ROBUST_LOSSES = ("huber", "cauchy")
#: Huber's constant: 95% efficiency at Gaussian noise (Huber 1981)
HUBER_K = 1.345


@dataclasses.dataclass(frozen=True)
class Spec:
    """Everything static about a fit: what jitted functions are specialised on.

    The robust losses' scale is data (``d["scale"]``), not part of the spec: one
    compiled solver serves every file, whatever its scale.
    """

    model: Model
    n_channels: int
    loss: str = "wls"

    @functools.cached_property
    def layout(self) -> Layout:
        return Layout(self.model, self.n_channels)

    @property
    def key(self) -> str:
        """A stable name for caches: model, channels and loss."""
        return f"{self.model.name}/{self.n_channels}/{self.loss}"


def check_loss(loss: str) -> str:
    if loss not in LOSSES:
        raise OptionError("loss", f"unknown loss '{loss}' (known: {', '.join(LOSSES)})")
    return loss


def default_loss_scale(samples: SampleSet) -> float:
    """The scale of the robust losses, one rule for single and batch fits.

    With sigmas the residuals are in units of sigma, and Huber's 1.345 is the
    classical choice; without, 1.345 times a robust spread of the values (5% of
    their MAD about the median, the scale of a relative error of a few per cent).
    """
    if samples.sigma is not None:
        return HUBER_K
    v = samples.values[samples.mask]
    mad = np.median(np.abs(v - np.median(v))) * 1.4826 if v.size else 0.0
    return float(HUBER_K * max(mad * 0.05, 1e-6))


def check_enough_samples(samples: SampleSet, model: Model, n_params: int | None = None) -> int:
    """Raise unless the fitted (unmasked) values outnumber the parameters; return their count.

    One value more than the parameters is the least that leaves a residual
    degree of freedom for an uncertainty estimate.
    """
    if not isinstance(samples, SampleSet):  # a file name: this message, not an AttributeError
        raise BrdfError(f"the samples are a SampleSet (brdffit.io.load_samples reads a file), not "
                        f"{type(samples).__name__} {samples!r:.60}")
    n_params = Layout(model, samples.n_channels).size if n_params is None else n_params
    n_obs = int(np.count_nonzero(samples.mask))
    if n_obs <= n_params:
        src = samples.provenance.get("file", "samples")
        masked = samples.mask.size - n_obs
        detail = f"{samples.n} samples x {samples.n_channels} channels" + (f", {masked} masked" if masked else "")
        raise BrdfError(f"{src}: {n_obs} values ({detail}) are too few for the {n_params} parameters of "
                        f"'{model.name}' (need at least {n_params + 1})")
    return n_obs


def bucket(n: int) -> int:
    """Pad sizes to a few shapes so that repeated fits reuse compiled code: 256, 512 and 1,024 rows for small
    sets (the compiled code costs more than their padding), then at most 25% waste."""
    if n <= 256:
        return 256
    if n <= 512:
        return 512
    if n <= 1024:
        return 1024
    p = 2 ** math.floor(math.log2(n))
    for f in (1.0, 1.25, 1.5, 1.75, 2.0):
        if n <= f * p:
            return int(f * p)
    return 2 * p  # pragma: no cover - the loop ends at 2 p


def prepare_data(samples: SampleSet, loss: str, n_pad: int | None = None, use_weights: bool = True,
                 loss_scale: float | None = None, packed: bool = False):
    """Struct-of-arrays data for the residual, padded to ``n_pad`` rows with zero weight.

    Keys: the six direction components ``ix .. oz`` (N,), the values ``y``, the
    residual weights ``w`` and the mask ``m`` (1 where a value is fitted) (N, C),
    ``cos_i`` (N,) for the cosine-weighted losses, and ``scale`` (a 0-d array),
    the robust losses' scale (:func:`default_loss_scale` unless given).  With ``packed``, also the one
    array (7 + 3C, N) whose rows they all are but ``scale`` (:func:`unpack`), returned beside them.
    """
    stacked, block = prepare_stack([samples], loss, n_pad or bucket(samples.n), use_weights, loss_scale, True)
    d = one_set(stacked, 0)
    return (d, block[:, 0]) if packed else d


#: the rows of a packed data set (:func:`prepare_data`), then y, w and m (C rows each, samples-major within)
PACKED = ("ix", "iy", "iz", "ox", "oy", "oz", "cos_i")


def unpack(block, n_channels: int, scale=1.0) -> dict:
    """The data dict of a packed set (7 + 3C, N) (numpy or, in a compiled call, jax.numpy): views of its rows.

    One array to put on the device instead of eleven: their per-array cost is 0.41 of a 4.8 ms warm fit
    (cook_torrance, 10,000 x 3)."""
    n, c = block.shape[-1], n_channels
    d = {k: block[i] for i, k in enumerate(PACKED)}
    for j, k in enumerate(("y", "w", "m")):  # prepare_stack's (C, N) rows hold an (N, C) array each
        d[k] = block[len(PACKED) + j * c:len(PACKED) + (j + 1) * c].reshape(n, c)
    d["scale"] = scale
    return d


def prepare_stack(sets, loss: str, n_pad: int, use_weights: bool = True, loss_scale: float | None = None,
                  with_block: bool = False):
    """:func:`prepare_data` of sets of one channel count, stacked along a leading axis (a batch's chunk), each
    written straight into its row of the stacked arrays (views of one block, every entry written once); with
    ``with_block`` also that block (7 + 3C, B, N)."""
    b, c = len(sets), sets[0].n_channels
    # the arrays are views of one block: allocating and first touching eleven arrays measured 10.5-13 ms for 104
    # sets of 2,560 x 3, one block 6 ms
    k0 = len(PACKED)
    block = aligned_empty((k0 + 3 * c, b, n_pad))
    out = {k: block[i] for i, k in enumerate(PACKED)}
    out.update({k: block[k0 + j * c:k0 + (j + 1) * c].reshape(b, n_pad, c) for j, k in enumerate(("y", "w", "m"))})
    out["scale"] = np.empty(b)
    robust = loss in ROBUST_LOSSES
    for i, samples in enumerate(sets):
        n = samples.n
        w = out["w"][i, :n]
        np.copyto(w, samples.mask)
        if samples.sigma is not None:
            w /= np.where(samples.sigma > 0, samples.sigma, np.inf)
        if use_weights and samples.weights is not None:
            w *= np.sqrt(samples.weights)[:, None]
        block[0:3, i, :n] = samples.wi.T  # one strided copy per direction, not one per component
        block[3:6, i, :n] = samples.wo.T
        cos_i = np.clip(samples.wi[:, 2], 0.0, 1.0, out=block[6, i, :n])
        if loss == "cosine":
            w *= cos_i[:, None]
        out["y"][i, :n] = np.where(samples.mask, samples.values, 0.0)
        out["m"][i, :n] = samples.mask
        # the scale only the robust losses use (their median of the values measured 0.1 ms a set of 2,500 x 3)
        out["scale"][i] = (default_loss_scale(samples) if robust else 1.0) if loss_scale is None else float(loss_scale)
        if n < n_pad:  # padding rows: zero weight, both directions along the normal (finite in every model)
            block[0:7, i, n:] = 0.0
            block[2, i, n:] = block[5, i, n:] = 1.0
            for k in ("y", "w", "m"):
                out[k][i, n:] = 0.0
    return (out, block) if with_block else out


#: bytes of alignment at which JAX's CPU client takes a numpy array without copying it
ALIGN = 64


def aligned_empty(shape) -> np.ndarray:
    """``np.empty(shape)`` (float64) starting on an :data:`ALIGN`-byte boundary.

    JAX's CPU client then uses the array's memory as it is: putting one fit's data (10,000 x 3 samples, eleven
    arrays) on the device measured 0.35-0.40 ms copied, 0.21 ms aligned (what is left is the per-array
    overhead); a batch part's 17 MB is not copied at all.  (numpy's own allocations of this size are 16-byte
    aligned.)  The arrays must not be written after they are put on the device: prepare_stack's are not.
    """
    n = int(np.prod(shape))
    buf = np.empty(n + ALIGN // 8)
    off = (-buf.ctypes.data % ALIGN) // 8
    return buf[off:off + n].reshape(shape)


def one_set(stacked: dict, i: int) -> dict:
    """Set ``i`` of stacked data (views, no copies)."""
    return {k: (v[i] if v.ndim > 1 else v[i:i + 1].reshape(())) for k, v in stacked.items()}


def predict(spec: Spec, x, d):
    """Model values (N, C) at the data's directions for the flat parameter vector x."""
    p = spec.layout.unflatten(x)
    f = spec.model.eval_soa(p, d["ix"], d["iy"], d["iz"], d["ox"], d["oy"], d["oz"])
    return jnp.broadcast_to(f, d["y"].shape)


def _robust(r, loss, scale):
    """Residual whose square is 2 rho(r): Huber and Cauchy as least-squares residuals."""
    a = jnp.abs(r) / scale
    if loss == "huber":
        big = a > 1.0
        return jnp.where(big, jnp.sign(r) * scale * jnp.sqrt(jnp.where(big, 2.0 * a - 1.0, 1.0)), r)
    if loss == "cauchy":
        small = a < 1e-8
        return jnp.where(small, r, jnp.sign(r) * scale * jnp.sqrt(jnp.log1p(jnp.where(small, 1.0, a * a))))
    return r


def residuals_from_prediction(spec: Spec, f, d):
    """The loss's residuals (N, C) from model values f (N, C)."""
    y, w, c = d["y"], d["w"], d["cos_i"][:, None]
    if spec.loss == "log":
        e = jnp.log1p(jnp.maximum(f, 0.0) * c) - jnp.log1p(jnp.maximum(y, -0.99) * c)
    elif spec.loss == "cbrt":
        e = jnp.cbrt(jnp.maximum(f, 0.0) * c + 1e-3) - jnp.cbrt(jnp.maximum(y, 0.0) * c + 1e-3)
    else:
        e = f - y
    return _robust(w * e, spec.loss, d["scale"])


def jacobian_groups(spec: Spec, idx=None):
    """Jacobian columns that share one forward-mode tangent: all the channels of a colour parameter.

    Channel c of a built-in model depends on channel c of each colour parameter
    alone (tested for every built-in model and sum), and so does each residual
    of every loss: a tangent of ones over kd[0..C-1] gives, in channel c, the
    derivative in kd[c].  A Jacobian then takes one tangent per parameter, not
    one per flat entry (cook_torrance in 3 channels: 3 instead of 7; a
    conductor's 11 entries: 5), the Curtis-Powell-Reid compression of a
    Jacobian whose sparsity is known.  A model of the user's may mix its
    channels: it keeps the plain Jacobian.

    ``idx``: the flat entries iterated (default all).  Returns (tangents (G, n),
    the group of each entry (n,), its channel mask (n, C)), or None where nothing
    would be saved.
    """
    layout, c = spec.layout, spec.n_channels
    if c == 1 or not is_builtin(spec.model):
        return None
    owner = np.repeat(np.arange(len(layout.sizes)), layout.sizes)
    chan = np.concatenate([np.arange(n) if s.per_channel else [-1] for s, n in zip(spec.model.params, layout.sizes)])
    idx = np.arange(layout.size) if idx is None else np.asarray(idx, int)
    owners, group = np.unique(owner[idx], return_inverse=True)
    if len(owners) == len(idx):
        return None
    tangents = (group[None, :] == np.arange(len(owners))[:, None]).astype(float)
    mask = ((chan[idx, None] < 0) | (chan[idx, None] == np.arange(c)[None, :])).astype(float)
    return tangents, group, mask


def residuals(spec: Spec, x, d):
    """The flat residual vector (N * C) at parameter vector x."""
    return residuals_from_prediction(spec, predict(spec, x, d), d).ravel()

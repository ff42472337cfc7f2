"""Flat parameter vectors for optimizers and samplers, and parsing of ``NAME=VALUE``."""

from __future__ import annotations

import dataclasses
import functools
from typing import Mapping, Sequence

import numpy as np

import jax.numpy as jnp
from .errors import BrdfError
from .models import Model, as_param_arrays, get_model


@dataclasses.dataclass(frozen=True)
class Layout:
    """Where each parameter of ``model`` lives in a flat vector, for ``n_channels`` colours.

    Colour parameters take ``n_channels`` entries each, shape parameters one.
    """

    model: Model
    n_channels: int = 1
    channel_names: tuple[str, ...] = ()

    def __post_init__(self):
        if not self.channel_names:
            names = ("value",) if self.n_channels == 1 else tuple(str(i) for i in range(self.n_channels))
            object.__setattr__(self, "channel_names", names)

    @functools.cached_property
    def sizes(self) -> tuple[int, ...]:
        return tuple(self.n_channels if s.per_channel else 1 for s in self.model.params)

    @functools.cached_property
    def size(self) -> int:
        return sum(self.sizes)

    @functools.cached_property
    def labels(self) -> tuple[str, ...]:
        out = []
        for s in self.model.params:
            if s.per_channel and self.n_channels > 1:
                out += [f"{s.name}[{c}]" for c in self.channel_names]
            else:
                out.append(s.name)
        return tuple(out)

    def _expand(self, attr, dtype=float) -> np.ndarray:
        """One entry per flat entry of each parameter's ``attr``, read-only: the arrays are kept (computed once
        per layout, where a fit asked for them dozens of times) and shared by every caller."""
        out = np.concatenate([np.full(n, getattr(s, attr), dtype) for s, n in zip(self.model.params, self.sizes)])
        out.setflags(write=False)
        return out

    @functools.cached_property
    def lower(self) -> np.ndarray:
        return self._expand("lower")

    @functools.cached_property
    def upper(self) -> np.ndarray:
        return self._expand("upper")

    @functools.cached_property
    def default(self) -> np.ndarray:
        return self._expand("default")

    @functools.cached_property
    def log_scale(self) -> np.ndarray:
        return self._expand("log_scale", bool)

    @functools.cached_property
    def per_channel(self) -> np.ndarray:
        return self._expand("per_channel", bool)

    def unflatten(self, x) -> dict:
        """Vector -> parameter dict (works on JAX tracers; colour params keep shape (C,))."""
        out, i = {}, 0
        for s, n in zip(self.model.params, self.sizes):
            out[s.name] = x[i : i + n] if s.per_channel else x[i]
            i += n
        return out

    def flatten(self, params: Mapping) -> np.ndarray:
        parts = []
        for s, n in zip(self.model.params, self.sizes):
            v = np.asarray(params[s.name], float)
            parts.append(np.broadcast_to(v, (n,)) if s.per_channel else np.reshape(v, (1,)))
        return np.concatenate(parts)

    def to_json(self, x) -> dict:
        """Vector -> {name: float or list of floats per channel}."""
        return params_to_json(self.model, self.unflatten(np.asarray(x, float)), self.n_channels)


def params_to_json(model: Model, params: Mapping, n_channels: int) -> dict:
    """{name: float, or a list of n_channels floats for colour parameters with several channels}.

    The one writer of parameters to JSON: fit files, truth files and the viewer's saves.
    """
    out = {}
    for s in model.params:
        v = np.asarray(params[s.name], float)
        if s.per_channel and n_channels > 1:
            out[s.name] = np.broadcast_to(v, (n_channels,)).tolist()
        else:
            out[s.name] = float(np.ravel(v)[0])
    return out


def parse_assignments(model: Model | str, items: Sequence[str], fill_defaults: bool = True) -> dict:
    """Parse ``["kd=0.5,0.3,0.2", "roughness=0.3"]`` for ``model``, validating names and bounds."""
    model = get_model(model)
    out = {}
    for item in items:
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise BrdfError(f"parameter '{item}': expected NAME=VALUE")
        if name in out:
            raise BrdfError(f"parameter '{name}' is given twice")
        spec = model.spec(name)
        try:
            vals = [float(t) for t in text.split(",")]
        except ValueError:
            raise BrdfError(f"parameter '{name}': '{text}' is not a number or comma list of numbers") from None
        if len(vals) > 1 and not spec.per_channel:
            raise BrdfError(f"parameter '{name}' of '{model.name}' is shared by all channels: give one number")
        out[name] = vals[0] if len(vals) == 1 else vals
    lens = {len(v) for v in out.values() if isinstance(v, list)}
    if len(lens) > 1:
        raise BrdfError(f"per-channel parameters have different channel counts: {sorted(lens)}")
    out = as_param_arrays(model, out)
    if fill_defaults:
        for s in model.params:
            out.setdefault(s.name, np.asarray(s.default))
    return out


def broadcast_channels(model: Model, params: Mapping, n_channels: int) -> dict:
    """Give every colour parameter shape (n_channels,), keep shape parameters scalar."""
    return {s.name: (jnp.broadcast_to(jnp.asarray(params[s.name]), (n_channels,)) if s.per_channel
                     else jnp.asarray(params[s.name])) for s in model.params}

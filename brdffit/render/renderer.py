"""The renderer's front: a caching :class:`Renderer`, :func:`render`, fitted materials and side-by-side comparisons.

Fit files are read by :func:`brdffit.results.load_fit` (the one reader).
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Any, Mapping, Sequence

import numpy as np

from ..errors import BrdfError
from ..models import Model, get_model
from ..results import FitEntry, load_fit, material
from ._compile import compile_count
from .gbuffer import GBuffer, Needs, _as_needs, check_size, geometry_pass
from .image import label_strip, side_by_side, tonemap, write_exr, write_png
from .scene import Camera, Light, as_scene
from .shade import Frame, lighting_pass


class Renderer:
    """A deferred renderer that keeps its G-buffer between frames.

    A change of model, parameters, lights, ambient or background re-runs the
    lighting pass only; a change of camera, scene (objects, transforms, maps)
    or size re-runs the geometry pass too.  A model that reads a target the
    cached G-buffer lacks (tangents, for an anisotropic model) re-runs the
    geometry pass once, keeping the union of targets; ``needs="all"`` writes
    every target up front, so that no model change ever does.

    Counters, for viewers and tests: ``geometry_passes``, ``lighting_passes``
    and ``compiles`` (renderer kernels traced, i.e. compiled, since this
    renderer was made; kernels are shared by all renderers in the process).
    ``timings`` holds the last frame's seconds per pass.
    """

    def __init__(self, scene: Any = "sphere", camera: Camera | None = None, size=(512, 512), *,
                 needs: Needs | str | None = None, dtype=np.float32, panels: int = 1, max_memory=None):
        from ..resources import check, render_bytes

        self.scene = as_scene(scene)
        self.camera = camera or Camera()
        self.size = check_size(size)
        w, h = self.size
        check(render_bytes(w, h, panels), f"a {w}x{h} render" + (f" of {panels} panels" if panels > 1 else ""),
              "size", max_memory)
        self.dtype = dtype
        self._fixed = _as_needs(needs, self.scene) if needs is not None else None
        self._gbuffer: GBuffer | None = None
        self._key = None
        self._capacities: dict[int, int] = {}
        self._tile_capacity = 0
        self._shapes: tuple = ()
        self.geometry_passes = 0
        self.lighting_passes = 0
        self.timings: dict[str, float] = {}
        self._traces0 = compile_count()

    @property
    def compiles(self) -> int:
        return compile_count() - self._traces0

    @property
    def capacities(self) -> tuple[int, ...]:
        """Work-item capacity per object, the largest seen (kernels are compiled for these shapes)."""
        return tuple(self._capacities.get(k, 0) for k in range(len(self.scene.objects)))

    @property
    def tile_capacity(self) -> int:
        """Tiles the G-buffer has room for, the largest seen."""
        return self._tile_capacity

    @property
    def gbuffer(self) -> GBuffer | None:
        """The cached G-buffer (None before the first frame)."""
        return self._gbuffer

    def invalidate(self) -> None:
        """Drop the cached G-buffer (the next frame runs the geometry pass)."""
        self._gbuffer = None

    def geometry(self, model: Model | str | None = None) -> GBuffer:
        """The G-buffer for the current scene and camera, re-run only when stale."""
        self.scene = as_scene(self.scene)
        self.size = check_size(self.size)
        key = (self.scene, self.camera, self.size)
        want = self._fixed or (Needs.of(model, self.scene) if model is not None else Needs())
        gb = self._gbuffer
        if gb is not None and self._key == key and gb.needs.covers(want):
            return gb
        if gb is not None and self._key == key:
            want = want | gb.needs  # same view, a model reading more: keep what the others read
        shapes = tuple(o.shape for o in self.scene.objects)  # transforms may move; the shapes stay
        if self._key is None or self._shapes != shapes or self._key[2] != self.size:
            self._capacities, self._tile_capacity = {}, 0
        self._shapes = shapes
        caps = self.capacities
        t0 = time.perf_counter()
        gb = geometry_pass(self.scene, self.camera, self.size, want, dtype=self.dtype, capacities=caps,
                           tile_capacity=self._tile_capacity)
        gb.planes["mask"].block_until_ready()
        self.timings["geometry"] = time.perf_counter() - t0
        # never shrink a capacity: the next view reuses the compiled kernels
        self._capacities = {k: max(c, self._capacities.get(k, 0)) for k, c in enumerate(gb.capacities)}
        self._tile_capacity = max(self._tile_capacity, len(gb.tiles))
        self._gbuffer, self._key = gb, key
        self.geometry_passes += 1
        return gb

    def render(self, model: Model | str, params: Mapping | None = None, lights: Sequence[Light] | None = None,
               ambient=0.0, background=(0.0, 0.0, 0.0), *, camera: Camera | None = None,
               scene: Any = None) -> Frame:
        """One frame; ``camera`` and ``scene`` (when given) replace the renderer's own."""
        if camera is not None:
            self.camera = camera
        if scene is not None:
            self.scene = as_scene(scene)
        self.timings = {}
        gb = self.geometry(model)
        t0 = time.perf_counter()
        frame = lighting_pass(gb, model, params, lights, ambient, background)
        frame.planes[0].block_until_ready()
        self.timings["lighting"] = time.perf_counter() - t0
        self.lighting_passes += 1
        return frame


def render(model: Model | str, params: Mapping | None = None, scene: Any = "sphere", camera: Camera | None = None,
           size=(512, 512), lights: Sequence[Light] | None = None, ambient=0.0, background=(0.0, 0.0, 0.0), *,
           needs: Needs | str | None = None, dtype=np.float32) -> Frame:
    """Render ``model`` with ``params`` (defaults where missing) on ``scene``: one geometry and one lighting pass.

    ``scene`` is a :class:`Scene`, an object or shape, ``"sphere"``, ``"plane"``
    or an OBJ path; ``lights`` default to four (key, fill, two directional).
    """
    scene = as_scene(scene)
    model = get_model(model)
    gb = geometry_pass(scene, camera, size, needs if needs is not None else Needs.of(model, scene), dtype=dtype)
    return lighting_pass(gb, model, params, lights, ambient, background)


def render_fit(fit: str | os.PathLike | Mapping | FitEntry, scene: Any = "sphere", camera: Camera | None = None,
               size=(512, 512), lights: Sequence[Light] | None = None, ambient=0.0, background=(0.0, 0.0, 0.0),
               *, index: int | None = None, renderer: Renderer | None = None) -> Frame:
    """Render a fitted material from a fit file or dict: the top-level fit, or ``fits[index]``."""
    if isinstance(fit, FitEntry):
        e = fit
    elif index is None:
        e = load_fit(fit).best
    else:
        entries = load_fit(fit).entries
        if not -len(entries) <= index < len(entries):
            raise BrdfError(f"fit index {index} out of range (the fit holds {len(entries)})")
        e = entries[index]
    r = renderer or Renderer(scene, camera, size)
    return r.render(e.model, e.params, lights, ambient, background)


@dataclasses.dataclass(frozen=True, eq=False)
class Comparison:
    """Several materials rendered under the same scene, camera and lights, side by side."""

    frames: tuple[Frame, ...]
    labels: tuple[str, ...]
    gap: int = 4

    def hdr(self) -> np.ndarray:
        """Linear radiance [H, n W + gaps, 3] (no labels)."""
        return side_by_side([f.rgb for f in self.frames], self.gap)

    def srgb8(self, exposure: float = 0.0, tone: str = "reinhard") -> np.ndarray:
        """Tone-mapped panels with a label strip below them."""
        panels = side_by_side([tonemap(f.planes, exposure, tone) for f in self.frames], self.gap)
        strip = label_strip(self.labels, self.frames[0].rgb.shape[1], self.gap)
        return np.concatenate([panels, strip], axis=0)

    def save_png(self, path, exposure: float = 0.0, tone: str = "reinhard") -> None:
        write_png(path, self.srgb8(exposure, tone))

    def save_exr(self, path, half: bool = False) -> None:
        write_exr(path, self.hdr(), half=half)


def compare(entries: Sequence, scene: Any = "sphere", camera: Camera | None = None, size=(512, 512),
            lights: Sequence[Light] | None = None, ambient=0.0, background=(0.0, 0.0, 0.0)) -> Comparison:
    """Render each entry (a fit file or dict: all its fits; a :class:`FitEntry`; a model name; or
    (model, params)) under the same light; one geometry pass serves them all.
    """
    items: list[FitEntry] = []
    for e in entries:
        if isinstance(e, FitEntry):
            items.append(e)
        elif isinstance(e, (str, os.PathLike)) and os.fspath(e).lower().endswith(".json") or isinstance(e, Mapping):
            items.extend(load_fit(e).entries)
        elif isinstance(e, (str, Model)):
            items.append(material(e, {}, complete=False))
        else:
            m, p = e
            items.append(material(m, dict(p), complete=False))
    if not items:
        raise BrdfError("nothing to compare")
    scene = as_scene(scene)
    needs = Needs()
    for e in items:
        needs = needs | Needs.of(e.model, scene)
    r = Renderer(scene, camera, size, needs=needs)
    frames = tuple(r.render(e.model, e.params, lights, ambient, background) for e in items)
    return Comparison(frames, tuple(e.label for e in items))

"""The deferred preview renderer: a geometry pass fills a G-buffer, a lighting pass shades it.

The lighting pass calls the model's own ``eval_soa``, the function the fitter
uses, so a preview cannot disagree with a fit::

    from brdffit.render import Renderer, Camera, PointLight
    r = Renderer("sphere", Camera(fov=35), size=(512, 512))
    frame = r.render("cook_torrance", {"kd": [0.5, 0.1, 0.1], "roughness": 0.3})
    frame.save_png("out.png"); frame.save_exr("out.exr", half=True)
    r.render("cook_torrance", {"roughness": 0.6})   # lighting pass only
    r.render("ggx", camera=r.camera.orbit(30))      # geometry pass again (tangents too)

or in one call, ``brdffit.render.render(model, params, scene, camera, size, lights)``.
The pieces: :func:`geometry_pass` (scene, camera, size, needs) -> :class:`GBuffer`,
and :func:`lighting_pass` (gbuffer, model, params, lights, ambient) -> :class:`Frame`.
"""

from __future__ import annotations

import sys
import types

from ._compile import TRACES, compile_count
from .gbuffer import TARGETS, GBuffer, Needs, geometry_pass, slots
from ..results import FitEntry
from .image import read_exr, tonemap, write_exr, write_png
from .renderer import Comparison, Renderer, compare, render, render_fit
from .scene import (Camera, DirectionalLight, Mesh, Object, Plane, PointLight, Scene, Sphere, Texture, Transform,
                    as_scene, builtin_scene, default_lights, load_obj, load_texture, parse_obj, write_obj)
from .shade import Frame, gbuffer_images, lighting_pass, prepare_params

# `brdffit.render` is this package once imported, and the function `render` when reached first through
# brdffit's lazy attribute hook; both spellings, brdffit.render(...) and brdffit.render.render(...), work
# in either order.
render.render = render


class _CallablePackage(types.ModuleType):
    def __call__(self, *args, **kwargs):
        return render(*args, **kwargs)


sys.modules[__name__].__class__ = _CallablePackage

__all__ = [
    "Camera", "Comparison", "DirectionalLight", "FitEntry", "Frame", "GBuffer", "Mesh", "Needs", "Object", "Plane",
    "PointLight", "Renderer", "Scene", "Sphere", "TARGETS", "TRACES", "Texture", "Transform", "as_scene",
    "builtin_scene", "compare", "compile_count", "default_lights", "gbuffer_images", "geometry_pass",
    "lighting_pass", "load_obj", "load_texture", "parse_obj", "prepare_params", "read_exr", "render",
    "render_fit", "slots", "tonemap", "write_exr", "write_obj", "write_png",
]

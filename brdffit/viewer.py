"""An interactive preview of fitted materials in Jupyter: the renderer behind ipywidgets controls.

``brdffit.viewer(fit, scene="sphere")`` shows the rendered material with controls for the model
(each fitted one, or any registered model at its defaults; for a posterior, a draw from the
chain), every parameter (a slider per channel within its bounds), one light (point or directional,
position or direction, colour, intensity), the ambient term, the object's position, scale and
rotation, the camera's orbit and distance, and the exposure.  Beside the image: a second pane
(another model under the same light, or the difference of the two) and an in-plane BRDF slice
plot, with the measured points when the fit file names its ``source`` samples.

Which pass a change re-runs is the :class:`~brdffit.render.Renderer`'s decision: the viewer keeps
one renderer with every G-buffer target (``needs=Needs.all()``), so a change of model, parameter,
light, ambient or exposure re-runs only the lighting pass on the cached G-buffer (even a switch to
an anisotropic model), and only a camera or object change re-runs the geometry pass.

Coalescing: every control only marks the view dirty.  Inside a running event loop (a Jupyter
kernel) the first mark schedules one :meth:`Viewer.flush` ``coalesce_s`` (20 ms) later with
``loop.call_later``; the marks that arrive before it runs do nothing more, and the flush reads the
controls' latest values.  The delay matters: the kernel handles one widget message per turn of the
loop, so a flush scheduled for the next turn (``call_soon``) would render every message of a drag
that queued up during the previous frame (measured: 8 queued updates draw 8 frames; with the delay,
one).  So at most one frame is pending and no stale frame is ever drawn.
The slice plot (about 0.1 s of matplotlib, against about 30 ms for a 512x512 frame) is redrawn
only when the material, the comparison or the slice angle changed, and in a later turn than the
image, so that the image never waits for it.
Outside a loop (tests, scripts) nothing renders until :meth:`Viewer.flush` is called.

Saving writes ``STEM.png`` (the tone-mapped image), ``STEM.exr`` (linear radiance) and
``STEM.json``, a fit file in the format ``brdffit fit`` writes (model, params, channels) plus a
``view`` entry holding the view settings and ``cli``, the ``brdffit render`` arguments that
reproduce the PNG pixel for pixel (:meth:`Viewer.cli_args`).  All three are written atomically.
"""

from __future__ import annotations

import asyncio
import dataclasses
import io
import os
import sys
import time
import types
from typing import Any, Mapping, Sequence

import numpy as np

from .angles import inplane, to_angles
from .errors import BrdfError
from .models import Model, list_models
from .params import params_to_json
from .render import (Camera, DirectionalLight, Needs, Object, PointLight, Renderer, Scene, Transform, as_scene,
                     tonemap, write_exr, write_png)
from .results import FitEntry, FitFile, load_fit, material, save_document

#: the viewer's light before any change: the preview's key light
DEFAULT_LIGHT = PointLight((3.0, 3.0, 3.5), (1.0, 1.0, 1.0), 60.0)
#: the CLI's default ambient radiance, so that an untouched view matches ``brdffit render``
DEFAULT_AMBIENT = 0.02


@dataclasses.dataclass(frozen=True)
class View:
    """Everything a frame depends on, read from the controls at flush time (plain Python values)."""

    entry: FitEntry
    light: PointLight | DirectionalLight
    ambient: float
    transform: Transform
    camera: Camera
    exposure: float
    other: FitEntry | None = None
    difference: bool = False


def _hex(rgb) -> str:
    return "#" + "".join(f"{int(round(255 * min(max(c, 0.0), 1.0))):02x}" for c in rgb)


def _unhex(text: str) -> tuple[float, float, float]:
    t = text.lstrip("#")
    if len(t) == 3:
        t = "".join(c * 2 for c in t)
    try:
        return tuple(int(t[k:k + 2], 16) / 255.0 for k in (0, 2, 4))
    except ValueError:
        raise BrdfError(f"colour '{text}': expected #rrggbb") from None


def _num(v: float) -> str:
    """A float as text that reads back to the same float (repr round-trips)."""
    return repr(float(v))


def _nums(vs) -> str:
    return ",".join(_num(v) for v in vs)


def _png_bytes(rgb8: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb8)).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _entries_of(source) -> tuple[list[FitEntry], FitFile | None]:
    """Fit entries and the fit file they came from (None for a bare model) from what the user passed."""
    if hasattr(source, "to_json"):  # a FitResult
        source = source.to_json()
    if isinstance(source, (str, os.PathLike)) and os.fspath(source).lower().endswith(".json") or \
            isinstance(source, Mapping):
        ff = load_fit(source)
        return list(ff.entries), ff
    if isinstance(source, (str, Model)):
        return [material(source, {}, complete=False)], None
    if isinstance(source, FitEntry):
        return [source], None
    if isinstance(source, tuple) and len(source) == 2:
        return [material(source[0], dict(source[1]), complete=False)], None
    if isinstance(source, Sequence):
        out = []
        for s in source:
            out.extend(_entries_of(s)[0])
        return out, None
    raise BrdfError(f"viewer: cannot show {type(source).__name__} (give a fit file, fit dict, FitResult, "
                    "model name or (model, params))")


class Viewer:
    """The preview widget.  Build it with :func:`viewer`; display it as the cell's last value.

    Tests drive it without a browser: set a control's ``.value`` (``v.controls["light.intensity"]``,
    ``v.params["kd[r]"]`` ...) and call :meth:`flush`; :attr:`frame` is the last rendered
    :class:`~brdffit.render.Frame`, :attr:`renderer` counts passes and compilations and
    :attr:`timings` holds the last flush's seconds per step.
    """

    def __init__(self, source, scene: Any = "sphere", *, size=(512, 512), light=None, ambient=DEFAULT_AMBIENT,
                 camera: Camera | None = None, exposure: float = 0.0, tone: str = "reinhard",
                 slice_theta: float | None = None, plot: bool = True, coalesce_s: float = 0.02):
        import ipywidgets as W

        self._W = W
        self.coalesce_s = float(coalesce_s)
        self.entries, self.fit_file = _entries_of(source)
        fitted = {e.model.name for e in self.entries}
        self.entries += [material(n, {}, label=f"{n} (defaults)", complete=False) for n in list_models()
                         if n not in fitted]
        self.scene_spec = os.fspath(scene) if isinstance(scene, (str, os.PathLike)) else None
        base = as_scene(scene)
        self._shape = base.objects[0].shape
        self._base_object = base.objects[0]
        self.base_camera = camera or Camera()
        self.tone = tone
        self.plot_enabled = plot
        self.renderer = Renderer(base, self.base_camera, size, needs=Needs.all())
        self._params = [dict(e.params) for e in self.entries]  # current values, exact until a slider moves
        self._quiet = False
        self._pending = True
        self._plot_stale = True  # the slice plot depends on the material, the comparison and theta_i only
        self._figure = None
        self._scheduled = False
        self.frame = None
        self.other_frame = None
        self.flushes = 0
        self.timings: dict[str, float] = {}
        self._chain = self._load_chain()
        self.samples = self._load_samples()
        self._build(light or DEFAULT_LIGHT, ambient, exposure, slice_theta)

    # --- sources -------------------------------------------------------------------
    def _load_chain(self):
        """(entry index, layout, flat chain) of the posterior, when the fit file saved its chain."""
        ff = self.fit_file
        if ff is None or not ff.chain_path or not os.path.isfile(ff.chain_path):
            return None
        k = next((i for i, e in enumerate(self.entries) if e.model.name == ff.best.model.name), None)
        if k is None:
            return None
        layout = self.entries[k].layout
        return k, layout, ff.chain().flat[:, :layout.size]

    def _load_samples(self):
        path = self.fit_file.source if self.fit_file is not None else None
        if not path or not os.path.isfile(path):
            return None
        from .io import load_samples

        try:
            return load_samples(path)
        except BrdfError:
            return None

    # --- widgets -------------------------------------------------------------------
    def _slider(self, desc, lo, hi, value, log=False, step=None, **kw):
        W = self._W
        style = {"description_width": "7em"}
        if log:
            lo = max(lo, hi * 1e-6)
            v = min(max(value, lo), hi)
            return W.FloatLogSlider(value=v, base=10, min=np.log10(lo), max=np.log10(hi), step=0.01,
                                    description=desc, style=style, readout_format=".4g", **kw)
        v = min(max(value, lo), hi)
        return W.FloatSlider(value=v, min=lo, max=hi, step=step or (hi - lo) / 500, description=desc,
                             style=style, readout_format=".4g", **kw)

    def _build(self, light, ambient, exposure, slice_theta):
        W = self._W
        c: dict[str, Any] = {}
        c["model"] = W.Dropdown(options=[(e.label, k) for k, e in enumerate(self.entries)], value=0,
                                description="model")
        if self._chain is not None:
            c["sample"] = W.IntSlider(value=0, min=0, max=len(self._chain[2]), description="posterior",
                                      tooltip="0: the fit; k: the k-th draw of the saved chain")
        point = isinstance(light, PointLight)
        c["light.kind"] = W.ToggleButtons(options=["point", "directional"], value="point" if point else "directional")
        xyz = light.position if point else light.direction
        for a, v in zip("xyz", xyz):
            c[f"light.{a}"] = self._slider(f"light {a}", -10.0, 10.0, v, step=0.01)
        c["light.colour"] = W.ColorPicker(value=_hex(light.colour), description="colour", concise=False)
        c["light.intensity"] = self._slider("intensity", 0.0, 1e4, light.intensity, log=True)
        c["ambient"] = self._slider("ambient", 0.0, 1.0, float(np.max(ambient)), step=0.001)
        t = self._base_object.transform
        for a, v in zip("xyz", t.position):
            c[f"position.{a}"] = self._slider(f"position {a}", -3.0, 3.0, v, step=0.01)
        c["scale"] = self._slider("scale", 0.05, 20.0, t.scale[0], log=True)
        for a, v in zip("xyz", t.rotation):
            c[f"rotate.{a}"] = self._slider(f"rotate {a}", -180.0, 180.0, v, step=0.5)
        off = np.subtract(self.base_camera.eye, self.base_camera.target)
        dist = float(np.linalg.norm(off))
        c["camera.yaw"] = self._slider("yaw", -180.0, 180.0, 0.0, step=0.5)
        c["camera.pitch"] = self._slider("pitch", -89.0, 89.0, 0.0, step=0.5)
        c["camera.distance"] = self._slider("distance", 0.5, 50.0, dist, log=True)
        c["exposure"] = self._slider("exposure", -10.0, 10.0, exposure, step=0.05)
        c["compare"] = W.Dropdown(options=[("none", -1)] + [(e.label, k) for k, e in enumerate(self.entries)],
                                  value=-1, description="compare")
        c["difference"] = W.Checkbox(value=False, description="difference image")
        c["slice.theta_i"] = self._slider("slice θi", 0.0, 89.0, self._default_slice(slice_theta), step=0.5)
        c["save.stem"] = W.Text(value="preview", description="save as")
        c["save"] = W.Button(description="save PNG + EXR + fit", icon="save")
        c["status"] = W.Label(value="")
        self.controls = c
        self.image = W.Image(format="png")
        self.other_image = W.Image(format="png", layout=W.Layout(display="none"))
        self.plot_image = W.Image(format="png", layout=W.Layout(display="" if self.plot_enabled else "none"))
        self.params: dict[str, Any] = {}
        self._param_box = W.VBox()
        self._make_param_sliders()

        for name, w in c.items():
            if name in ("save", "save.stem", "status"):
                continue
            w.observe(self._on_change(name), names="value")
        c["save"].on_click(lambda _b: self._save_clicked())

        def box(*names):
            return W.VBox([c[n] for n in names if n in c])

        tabs = W.Tab(children=[
            W.VBox([box("model", "sample"), self._param_box]),
            box("light.kind", "light.x", "light.y", "light.z", "light.colour", "light.intensity", "ambient"),
            box("position.x", "position.y", "position.z", "scale", "rotate.x", "rotate.y", "rotate.z"),
            box("camera.yaw", "camera.pitch", "camera.distance", "exposure"),
            box("compare", "difference", "slice.theta_i"),
            box("save.stem", "save", "status"),
        ])
        tabs.titles = ("material", "light", "object", "camera", "compare", "save")
        self.widget = W.VBox([W.HBox([self.image, self.other_image, self.plot_image]), tabs])

    def _default_slice(self, slice_theta):
        if slice_theta is not None:
            return float(slice_theta)
        if self.samples is not None:
            th = np.round(np.degrees(to_angles(self.samples.wi)[0]))
            vals, counts = np.unique(th, return_counts=True)
            return float(vals[np.argmax(counts)])
        return 30.0

    def _make_param_sliders(self):
        """One slider per parameter and channel of the current model, within the parameter's bounds."""
        k = self.controls["model"].value
        e = self.entries[k]
        cur = {**e.model.defaults(), **self._params[k]}
        sliders = {}
        for s in e.model.params:
            v = np.atleast_1d(np.asarray(cur[s.name], float))
            names = [f"{s.name}[{ch}]" for ch in e.channels] if s.per_channel and len(e.channels) > 1 else [s.name]
            for j, label in enumerate(names):
                hi = s.upper if np.isfinite(s.upper) else max(10.0 * float(v.max()), 1.0)
                log = s.log_scale or (hi > 100.0 * max(s.lower, 1e-300) and hi > 100.0)
                w = self._slider(label, s.lower, hi, float(v[min(j, v.size - 1)]), log=log)
                w.observe(self._on_param(k, s.name, j if len(names) > 1 else None), names="value")
                sliders[label] = w
        self.params = sliders
        self._param_box.children = tuple(sliders.values())

    def _set_quietly(self, widget, value):
        self._quiet = True
        try:
            widget.value = value
        finally:
            self._quiet = False

    # --- changes and coalescing ----------------------------------------------------------
    def _on_param(self, k, name, channel):
        def handler(change):
            if self._quiet:
                return
            e = self.entries[k]
            if channel is None:
                self._params[k][name] = float(change["new"])
            else:
                cur = self._params[k].get(name, e.model.spec(name).default)
                vals = list(np.broadcast_to(np.asarray(cur, float), (len(e.channels),)).tolist())
                vals[channel] = float(change["new"])
                self._params[k][name] = vals
            self._plot_stale = True
            self.touch()
        return handler

    def _on_change(self, name):
        def handler(change):
            if self._quiet:
                return
            if name == "model":
                self._make_param_sliders()
            elif name == "sample":
                self._apply_sample(int(change["new"]))
            if name in ("model", "sample", "compare", "slice.theta_i"):
                self._plot_stale = True
            self.touch()
        return handler

    def _apply_sample(self, k: int):
        idx, layout, flat = self._chain
        e = self.entries[idx]
        self._params[idx] = dict(e.params) if k == 0 else layout.to_json(flat[k - 1])
        if self.controls["model"].value == idx:
            self._make_param_sliders()

    def touch(self) -> None:
        """Mark the view dirty; in a running event loop, schedule one flush for all marks until it runs."""
        self._pending = True
        if self._scheduled:
            return
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:
            return  # no loop (a test or a script): flush() renders
        self._scheduled = True
        loop.call_later(self.coalesce_s, self._scheduled_flush)

    def _scheduled_flush(self):
        self._scheduled = False
        try:
            self.flush(plot=False)
        except BrdfError as e:
            self.controls["status"].value = f"error: {e}"
            return
        if self.plot_enabled and self._plot_stale:
            asyncio.get_running_loop().call_soon(self._scheduled_plot)

    def _scheduled_plot(self):
        if self._scheduled:  # a newer frame is on its way: it schedules the plot again
            return
        try:
            self.flush_plot()
        except BrdfError as e:
            self.controls["status"].value = f"error: {e}"

    def flush_plot(self) -> None:
        """Redraw the slice plot if a change made it stale."""
        if self.plot_enabled and self._plot_stale:
            self._plot_stale = False
            t0 = time.perf_counter()
            self.plot_image.value = self.slice_png()
            self.timings["plot"] = time.perf_counter() - t0

    # --- the view -------------------------------------------------------------------
    def entry(self) -> FitEntry:
        """The current model with its current parameters (defaults filled in)."""
        k = self.controls["model"].value
        e = self.entries[k]
        return FitEntry(e.model, {**e.model.defaults(), **self._params[k]}, e.channels, e.label)

    def view(self) -> View:
        """The current settings, read from the controls."""
        c = self.controls
        xyz = tuple(float(c[f"light.{a}"].value) for a in "xyz")
        colour, intensity = _unhex(c["light.colour"].value), float(c["light.intensity"].value)
        light = PointLight(xyz, colour, intensity) if c["light.kind"].value == "point" else \
            DirectionalLight(xyz, colour, intensity)
        s = float(c["scale"].value)
        transform = Transform(tuple(float(c[f"position.{a}"].value) for a in "xyz"), (s, s, s),
                              tuple(float(c[f"rotate.{a}"].value) for a in "xyz"))
        camera = self.base_camera.orbit(float(c["camera.yaw"].value), float(c["camera.pitch"].value),
                                        float(c["camera.distance"].value))
        other = None
        if c["compare"].value >= 0:
            k = c["compare"].value
            e = self.entries[k]
            other = FitEntry(e.model, {**e.model.defaults(), **self._params[k]}, e.channels, e.label)
        return View(self.entry(), light, float(c["ambient"].value), transform, camera, float(c["exposure"].value),
                    other, bool(c["difference"].value))

    def scene(self, view: View | None = None) -> Scene:
        view = view or self.view()
        o = self._base_object
        return Scene((Object(self._shape, view.transform, o.albedo_map, o.roughness_map, o.specular_map),))

    def flush(self, force: bool = False, plot: bool = True):
        """Render the pending change now (at most one frame, from the controls' latest values).

        ``plot=False`` leaves a stale slice plot for :meth:`flush_plot` (the event loop's path: the
        image first, the plot, about 0.1 s of matplotlib, in a later turn).
        """
        if not (self._pending or force):
            return self.frame
        self._pending = False
        t0 = time.perf_counter()
        v = self.view()
        r = self.renderer
        frame = r.render(v.entry.model, v.entry.params, [v.light], v.ambient, camera=v.camera, scene=self.scene(v))
        timings = dict(r.timings)
        other = None
        if v.other is not None:
            other = r.render(v.other.model, v.other.params, [v.light], v.ambient)
            timings["lighting_other"] = r.timings["lighting"]
        t1 = time.perf_counter()
        main8 = frame.srgb8(v.exposure, self.tone)
        images = {"main": _png_bytes(main8)}
        if other is not None:
            if v.difference:
                diff = tuple(np.abs(np.asarray(a) - np.asarray(b)) for a, b in zip(frame.planes, other.planes))
                images["other"] = _png_bytes(tonemap(diff, v.exposure, self.tone))
            else:
                images["other"] = _png_bytes(other.srgb8(v.exposure, self.tone))
        timings["display"] = time.perf_counter() - t1
        if plot and self.plot_enabled and self._plot_stale:
            self._plot_stale = False
            t2 = time.perf_counter()
            images["plot"] = self.slice_png(v)
            timings["plot"] = time.perf_counter() - t2
        with self.image.hold_sync():
            self.image.value = images["main"]
            self.other_image.layout.display = "" if "other" in images else "none"
            if "other" in images:
                self.other_image.value = images["other"]
            if "plot" in images:
                self.plot_image.value = images["plot"]
        self.frame, self.other_frame, self.srgb = frame, other, main8
        timings["total"] = time.perf_counter() - t0
        self.timings = timings
        self.flushes += 1
        return frame

    # --- the slice plot ----------------------------------------------------------------
    def slice_curve(self, entry: FitEntry, theta_i: float, n: int = 181):
        """f(wi, wo) in the plane of incidence: wi at ``theta_i``, wo from -89 to 89 deg (+: specular side)."""
        import jax

        from .render import prepare_params

        x = np.linspace(-89.0, 89.0, n)
        ti = np.radians(theta_i)
        wi = np.broadcast_to([np.sin(ti), 0.0, np.cos(ti)], (n, 3))
        wo = np.stack([-np.sin(np.radians(x)), np.zeros(n), np.cos(np.radians(x))], axis=1)
        fn = _SLICE_FNS.get(entry.model.name)
        if fn is None:
            fn = _SLICE_FNS[entry.model.name] = jax.jit(entry.model.eval)
        p = prepare_params(entry.model, entry.params, np.float64)
        return x, np.asarray(fn(p, wi, wo))

    def measured_slice(self, theta_i: float, tol: float = 1.0):
        """Measured in-plane samples at ``theta_i`` (within ``tol`` deg): (signed theta_o, values) or None."""
        s = self.samples
        if s is None:
            return None
        keep, ti, signed = inplane(s.wi, s.wo)
        sel = keep & (np.abs(ti - theta_i) <= tol)
        if not np.any(sel):
            return None
        return signed[sel], s.values[sel]

    def slice_png(self, view: View | None = None) -> bytes:
        """The in-plane slice of the current model (and the compared one, and the measured points) as PNG."""
        view = view or self.view()
        th = float(self.controls["slice.theta_i"].value)
        if self._figure is None:
            # One Agg figure whose lines are replaced: a new figure (or cla) rebuilds every tick and
            # the title, and costs several times more than the drawing (measured, ~0.3 s against ~40 ms).
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure
            from matplotlib.ticker import NullLocator

            fig = Figure(figsize=(4.2, 3.4), dpi=80)
            FigureCanvasAgg(fig)
            fig.subplots_adjust(left=0.17, right=0.97, bottom=0.14, top=0.93)
            ax = fig.add_subplot()
            ax.set_yscale("log")
            ax.yaxis.set_minor_locator(NullLocator())
            ax.set_xlim(-90.0, 90.0)
            ax.set_xlabel("theta_o in the plane of incidence (deg; +: specular side)", fontsize=8)
            ax.set_ylabel("f (1/sr)")
            title = ax.text(0.02, 0.98, "", transform=ax.transAxes, fontsize=8, va="top")
            self._figure = fig, ax, title
        fig, ax, title = self._figure
        for artist in [*ax.lines, *ax.texts[1:]]:
            artist.remove()
        if ax.get_legend() is not None:
            ax.get_legend().remove()
        colours = ("tab:red", "tab:green", "tab:blue")
        curves = [(view.entry, "-", 1.5)] + ([(view.other, "--", 1.0)] if view.other is not None else [])
        ys = []
        for entry, ls, lw in curves:
            x, f = self.slice_curve(entry, th)
            for ch in range(f.shape[1]):
                ax.plot(x, np.maximum(f[:, ch], 1e-6), color=colours[ch % 3], lw=lw, ls=ls,
                        label=entry.label if ch == 0 else None)
            ys.append(f)
        m = self.measured_slice(th)
        if m is not None:
            for ch in range(m[1].shape[1]):
                ax.plot(m[0], np.maximum(m[1][:, ch], 1e-6), ".", ms=3, color=colours[ch % 3],
                        label="measured" if ch == 0 else None)
            ys.append(m[1])
        top = max(float(np.max(y)) for y in ys)
        top = top if np.isfinite(top) and top > 0 else 1.0
        ax.set_ylim(max(top * 1e-4, 1e-6), top * 2.0)
        ax.axvline(th, color="0.6", lw=0.8)
        title.set_text(f"in-plane slice, theta_i = {th:g} deg")
        ax.legend(fontsize=7, loc="upper right")
        fig.canvas.draw()
        return _png_bytes(np.asarray(fig.canvas.buffer_rgba())[..., :3])

    # --- saving ------------------------------------------------------------------------
    def cli_args(self, fit_path, png_path, exr_path=None) -> list[str]:
        """``brdffit render`` arguments that reproduce the current main image from the saved fit file."""
        if self.scene_spec is None:
            raise BrdfError("the viewer's scene was given as an object: the CLI needs sphere, plane or an OBJ path")
        if any(t is not None for t in (self._base_object.albedo_map, self._base_object.roughness_map,
                                       self._base_object.specular_map)):
            raise BrdfError("the viewer's scene has texture maps: pass them to brdffit render yourself")
        v = self.view()
        light = v.light
        spec = (f"point:{_nums(light.position)}" if isinstance(light, PointLight) else
                f"dir:{_nums(light.direction)}") + f":{_num(light.intensity)}:{_nums(light.colour)}"
        cam = v.camera
        w, h = self.renderer.size
        args = [os.fspath(fit_path), "-o", os.fspath(png_path)]
        if exr_path is not None:
            args += ["--exr", os.fspath(exr_path)]
        args += ["--scene", self.scene_spec, "--size", f"{w},{h}", "--light", spec, "--ambient", _num(v.ambient),
                 "--exposure", _num(v.exposure), "--tone", self.tone, "--eye", _nums(cam.eye),
                 "--target", _nums(cam.target), "--fov", _num(cam.fov), "--position", _nums(v.transform.position),
                 "--scale", _nums(v.transform.scale), "--rotate", _nums(v.transform.rotation)]
        if cam.up != Camera().up:
            raise BrdfError("the camera's up vector is not +y: brdffit render has no option for it")
        return args

    def fit_json(self, fit_path="FIT.json", png_path="OUT.png", exr_path=None) -> dict:
        """The current material as a fit file (``brdffit fit``'s format), with the view under ``view``."""
        e = self.entry()
        params = params_to_json(e.model, {**e.model.defaults(), **e.params}, len(e.channels))
        v = self.view()
        out = {"model": e.model.name, "params": params, "channels": list(e.channels), "label": e.label}
        if self.fit_file is not None and self.fit_file.source:
            out["source"] = self.fit_file.source
        view = {"light": {"kind": type(v.light).__name__, **dataclasses.asdict(v.light)}, "ambient": v.ambient,
                "camera": dataclasses.asdict(v.camera), "transform": dataclasses.asdict(v.transform),
                "exposure": v.exposure, "tone": self.tone, "size": list(self.renderer.size)}
        try:
            view["cli"] = ["brdffit", "render", *self.cli_args(fit_path, png_path, exr_path)]
        except BrdfError as err:
            view["cli_unavailable"] = str(err)
        out["view"] = view
        return out

    def save(self, stem) -> tuple[str, str, str]:
        """Write STEM.png, STEM.exr and STEM.json atomically; returns the three paths."""
        stem = os.fspath(stem)
        for suffix in (".png", ".exr", ".json"):
            if stem.lower().endswith(suffix):
                stem = stem[: -len(suffix)]
        png, exr, fit = stem + ".png", stem + ".exr", stem + ".json"
        self.flush()
        v = self.view()
        # the saved frame is rendered as `brdffit render` renders it (a renderer with only the targets this
        # model needs): the viewer's own G-buffer holds every target, and its kernels may round the last
        # float32 bit differently
        scene = self.scene(v)
        r = Renderer(scene, v.camera, self.renderer.size, needs=Needs.of(v.entry.model, scene))
        frame = r.render(v.entry.model, v.entry.params, [v.light], v.ambient)
        write_png(png, frame.srgb8(v.exposure, self.tone))
        write_exr(exr, frame.planes)
        save_document(fit, self.fit_json(fit, png, exr))
        return png, exr, fit

    def _save_clicked(self):
        try:
            paths = self.save(self.controls["save.stem"].value)
            self.controls["status"].value = "wrote " + ", ".join(paths)
        except (BrdfError, OSError) as e:
            self.controls["status"].value = f"error: {e}"

    def _repr_mimebundle_(self, **kwargs):
        self.flush()
        return self.widget._repr_mimebundle_(**kwargs)


_SLICE_FNS: dict[str, Any] = {}


def viewer(fit_or_model_and_params, scene: Any = "sphere", **kwargs) -> Viewer:
    """An interactive preview: a fit file / dict / FitResult, a model name, or (model, params).

    Keywords go to :class:`Viewer` (``size``, ``light``, ``ambient``, ``camera``, ``exposure``,
    ``tone``, ``slice_theta``, ``plot``).  Show it as a cell's last value; it renders the first
    frame then.
    """
    return Viewer(fit_or_model_and_params, scene, **kwargs)


# `brdffit.viewer` is this module once imported, and the function when reached first through brdffit's lazy
# attribute hook; calling either works.
viewer.viewer = viewer


class _CallableModule(types.ModuleType):
    def __call__(self, *args, **kwargs):
        return viewer(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule

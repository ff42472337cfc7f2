"""glTF 2.0: the fitted material as a ``.gltf`` material in the metallic-roughness model (pygltflib).

Exact for the ``gltf`` model (the specification's Appendix B BRDF): baseColorFactor, metallicFactor,
roughnessFactor.  Any other model is written as its nearest glTF material: the core model fitted first,
then, where it leaves more than :data:`CORE_ENOUGH` median relative difference, the core model with
``KHR_materials_ior`` (ior), ``KHR_materials_specular`` (specularFactor) and ``KHR_materials_anisotropy``
(anisotropyStrength, and anisotropyRotation pi/2 where the lobe is longer along the bitangent), each
written only where it differs from its default.  The file holds the material alone (``materials[0]``);
a mesh that uses it names it by index.  The export's metadata is in ``materials[0].extras.brdffit``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..atomic import write_text
from ..errors import BrdfError
from ..models import get_model
from ..results import FitEntry
from . import Target, directions, fit_target

#: the core model is kept when its median relative difference is below this
CORE_ENOUGH = 1e-3
#: an extension is written where its value differs from the default by more than this
DEFAULT_TOL = 1e-6


def check_channels(entry: FitEntry) -> None:
    if len(entry.channels) not in (1, 3):
        raise BrdfError(f"glTF colours are RGB: the fit has {len(entry.channels)} channels "
                        f"({', '.join(entry.channels)}); fit one channel or three")


def target(entry: FitEntry, fitfile, samples=None) -> Target:
    """``gltf`` as it is, else the nearest core glTF material, else one with KHR_materials_* extensions."""
    if entry.model.name in ("gltf", "gltf~ext"):
        return Target(entry.model, dict(entry.params), tuple(entry.channels), True)
    wi, wo, where = directions(entry.model, fitfile, samples)
    best = fit_target(entry, ["gltf"], wi, wo, where)
    if best.median_rel > CORE_ENOUGH or entry.model.anisotropic:
        ext = fit_target(entry, ["gltf~ext"], wi, wo, where, rotate=entry.model.anisotropic)
        if ext.median_rel < 0.9 * best.median_rel:
            best = ext
            if float(best.params["metallic"]) >= 1.0 - DEFAULT_TOL:  # a metal: ior and specular change nothing
                best = dataclasses.replace(best, params={**best.params, "ior": 1.5, "specular": 1.0})
    return best


def _rgb(v, channels) -> list[float]:
    return [float(a) for a in np.broadcast_to(np.atleast_1d(np.asarray(v, float)), (3,))]


def material_json(target: Target, name: str, meta: dict) -> tuple[dict, list[str]]:
    """The glTF material object (as JSON) and the extensions it uses."""
    p = dict(target.params)
    mat = {"name": name,
           "pbrMetallicRoughness": {"baseColorFactor": _rgb(p["base_color"], target.channels) + [1.0],
                                    "metallicFactor": float(p["metallic"]), "roughnessFactor": float(p["roughness"])},
           "extras": {"brdffit": meta}}
    ext = {}
    if target.model.name == "gltf~ext":
        if abs(float(p["ior"]) - 1.5) > DEFAULT_TOL:
            ext["KHR_materials_ior"] = {"ior": float(p["ior"])}
        if abs(float(p["specular"]) - 1.0) > DEFAULT_TOL:
            ext["KHR_materials_specular"] = {"specularFactor": float(p["specular"])}
        if float(p["anisotropy"]) > DEFAULT_TOL:
            ext["KHR_materials_anisotropy"] = {"anisotropyStrength": float(p["anisotropy"]),
                                               "anisotropyRotation": float(target.extra.get("rotation", 0.0))}
    if ext:
        mat["extensions"] = ext
    return mat, sorted(ext)


def document(target: Target, meta: dict, name: str = "material"):
    """A pygltflib ``GLTF2`` holding the material."""
    from pygltflib import GLTF2, Asset, Material

    from .. import __version__

    mat, used = material_json(target, name, meta)
    g = GLTF2(asset=Asset(version="2.0", generator=f"brdffit {__version__}"))
    g.materials.append(Material.from_dict(mat))
    if used:
        g.extensionsUsed = list(used)
    return g


def write(target: Target, out: str, meta: dict, name: str = "material"):
    g = document(target, meta, name)
    text = g.to_json()
    write_text(out, text if text.endswith("\n") else text + "\n")
    return [out], g


def read_params(path) -> dict:
    """The material of a ``.gltf`` written by :func:`write`, as parameters of ``gltf`` / ``gltf~ext``
    (and ``rotation``); for the tests and for round trips."""
    from pygltflib import GLTF2

    g = GLTF2().load(str(path))
    if not g.materials:
        raise BrdfError(f"{path}: holds no material")
    m = g.materials[0]
    pbr = m.pbrMetallicRoughness
    ext = m.extensions or {}
    out = {"base_color": list(pbr.baseColorFactor[:3]), "metallic": pbr.metallicFactor,
           "roughness": pbr.roughnessFactor}
    if ext:
        out.update(ior=ext.get("KHR_materials_ior", {}).get("ior", 1.5),
                   specular=ext.get("KHR_materials_specular", {}).get("specularFactor", 1.0),
                   anisotropy=ext.get("KHR_materials_anisotropy", {}).get("anisotropyStrength", 0.0),
                   rotation=ext.get("KHR_materials_anisotropy", {}).get("anisotropyRotation", 0.0))
    return out


def model_of(params: dict):
    """The brdffit model that evaluates a material read by :func:`read_params`."""
    return get_model("gltf~ext" if "ior" in params else "gltf")


__all__ = ["CORE_ENOUGH", "check_channels", "document", "material_json", "model_of", "read_params", "target",
           "write"]

"""``brdffit models`` and ``brdffit eval``."""

from __future__ import annotations

import math


def add_parser(sub):
    p = sub.add_parser("models", help="list the models with parameters, bounds and citations")
    p.add_argument("name", nargs="?", help="show one model (or a sum such as lambert+ggx)")
    p.set_defaults(run=run_models)

    e = sub.add_parser("eval", help="evaluate a model at one pair of directions")
    e.add_argument("model")
    e.add_argument("--param", "-p", action="append", default=[], metavar="NAME=VALUE",
                   help="parameter value; per channel as kd=0.5,0.3,0.2 (default: the model's default)")
    e.add_argument("--wi", required=True, metavar="THETA,PHI", help="toward the light, degrees")
    e.add_argument("--wo", required=True, metavar="THETA,PHI", help="toward the viewer, degrees")
    e.set_defaults(run=run_eval)


def parse_angle_pair(text: str, what: str) -> tuple[float, float]:
    from brdffit.errors import BrdfError

    parts = text.split(",")
    try:
        theta, phi = (float(t) for t in parts)
    except ValueError:
        raise BrdfError(f"{what} '{text}': expected THETA,PHI in degrees") from None
    if not (math.isfinite(theta) and math.isfinite(phi)):
        raise BrdfError(f"{what} '{text}': angles must be finite")
    if not 0.0 <= theta <= 180.0:
        raise BrdfError(f"{what} '{text}': theta must lie in [0, 180] degrees")
    return math.radians(theta), math.radians(phi)


def run_models(args):
    import brdffit

    names = [args.name] if args.name else brdffit.list_models()
    for n in names:
        m = brdffit.get_model(n)
        flags = [f for f, on in (("anisotropic", m.anisotropic), ("not energy-conserving", not m.energy_conserving),
                                 ("not reciprocal", not m.reciprocal)) if on]
        print(f"{m.name}" + (f"  ({', '.join(flags)})" if flags else ""))
        print(f"    {m.citation}")
        for s in m.params:
            kind = "per channel" if s.per_channel else "shared"
            unit = f" {s.unit}" if s.unit and s.unit != "1" else ""
            print(f"    {s.name:<14} [{s.lower:g}, {s.upper:g}]{unit}  default {s.default:g}  {kind}  {s.doc}")
    return 0


def run_eval(args):
    import numpy as np

    import brdffit

    m = brdffit.get_model(args.model)
    params = brdffit.parse_assignments(m, args.param)
    wi = brdffit.spherical_to_dir(*parse_angle_pair(args.wi, "--wi"))
    wo = brdffit.spherical_to_dir(*parse_angle_pair(args.wo, "--wo"))
    value = np.atleast_1d(np.asarray(m.eval(params, wi, wo)))
    print(" ".join(f"{v:.10g}" for v in value))
    return 0

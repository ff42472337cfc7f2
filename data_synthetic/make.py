"""Regenerate the synthetic materials of data_synthetic/, byte for byte.

    python data_synthetic/make.py                # rewrite the files beside this script
    python data_synthetic/make.py --out DIR      # write them to DIR instead
    python data_synthetic/make.py --check        # regenerate into a temporary folder, compare bytes
    python data_synthetic/make.py --merl FILE.binary   # a MERL-format material (35 MB, not committed)

Each material is ``brdffit.synth.generate`` with a fixed seed; its parameters
are chosen so that a least-squares fit of its own model on its own geometry
recovers them (every parameter's Fisher-information standard error is well
under 1% of its value, save the complex IOR of sharp_metal at about 2%).
The README.md of this folder is written from the same table.
"""

from __future__ import annotations

import argparse
import filecmp
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent

#: name, description, model, parameters, geometry and its options, instrument, seed
MATERIALS = [
    dict(name="red_plastic", about="red plastic: a red diffuse base under a smooth dielectric coat",
         model="cook_torrance", params=["kd=0.6,0.08,0.05", "f0=0.04,0.04,0.04", "roughness=0.45"],
         geometry="gonio", options=dict(theta_i_step=15.0, theta_o_step=5.0, phi_o_step=15.0),
         noise=dict(gain=0.02, floor=5e-4), seed=1),
    dict(name="brushed_metal", about="brushed aluminium, one channel: sharp across the brushing (x), wide along it",
         model="ggx", params=["kd=0.03", "f0=0.9", "alpha_x=0.1", "alpha_y=0.35"],
         geometry="gonio", options=dict(theta_i_step=15.0, theta_i_max=60.0, theta_o_step=5.0, phi_o_step=15.0),
         noise=dict(gain=0.02, floor=1e-3, jitter=0.1), seed=2),
    dict(name="matte_clay", about="unglazed terracotta: rough diffuse, brighter toward retro-reflection",
         model="oren_nayar", params=["albedo=0.55,0.36,0.25", "sigma=0.35"],
         geometry="hemisphere", options=dict(n=1500), noise=dict(gain=0.02, floor=1e-3), seed=3),
    dict(name="glossy_paint", about="blue gloss paint measured in the plane of incidence, with a 2-degree blind cone",
         model="blinn_phong", params=["kd=0.08,0.2,0.55", "ks=3,3,3", "exponent=150"],
         geometry="inplane", options=dict(theta_o_step=1.0),
         noise=dict(gain=0.02, floor=1e-3, jitter=0.05, blind_cone=2.0), seed=4),
    dict(name="sharp_metal", about="polished copper, alpha 0.05, on a MERL-style half/difference grid",
         model="ggx_conductor",
         params=["kd=0.01", "eta=0.27,0.68,1.22", "k=3.61,2.63,2.29", "alpha_x=0.05", "alpha_y=0.05"],
         geometry="merl", options=dict(subsample=6, rotate=True), noise=dict(gain=0.02, floor=1e-3), seed=5),
]

#: The MERL-format material of --merl: red_plastic's parameters on the full grid.
MERL = dict(name="red_plastic_merl", model="cook_torrance",
            params=["kd=0.6,0.08,0.05", "f0=0.04,0.04,0.04", "roughness=0.45"],
            geometry="merl", options=dict(), noise=dict(gain=0.01), seed=6)


def build(m: dict):
    from brdffit import synth

    return synth.generate(m["model"], m["params"], m["geometry"], m["seed"], synth.Instrument(**m["noise"]),
                          **m["options"])


def readme() -> str:
    rows = []
    for m in MATERIALS:
        opts = ", ".join(f"{k}={v}" for k, v in m["options"].items())
        noise = ", ".join(f"{k}={v}" for k, v in m["noise"].items())
        rows.append(f"| `{m['name']}.csv` | {m['about']} | `{m['model']}` | {'; '.join(m['params'])} | "
                    f"`{m['geometry']}` ({opts}) | {noise} | {m['seed']} |")
    return README.format(table="\n".join(rows))


def write_all(out: Path) -> list[Path]:
    from brdffit import synth
    from brdffit.atomic import write_text

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for m in MATERIALS:
        samples, truth = build(m)
        paths += synth.write_generated(out / f"{m['name']}.csv", samples, truth)
    write_text(out / "README.md", readme())
    return paths + [out / "README.md"]


def write_merl(path: Path) -> None:
    from brdffit import synth

    samples, truth = build(MERL)
    synth.write_generated(path, samples, truth)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=HERE, help="folder to write (default: beside this script)")
    p.add_argument("--check", action="store_true", help="regenerate into a temporary folder and compare bytes")
    p.add_argument("--merl", type=Path, metavar="FILE.binary", help="write the MERL-format material there instead")
    args = p.parse_args(argv)
    if args.merl:
        write_merl(args.merl)
        print(f"wrote {args.merl} and its truth file")
        return 0
    if args.check:
        with tempfile.TemporaryDirectory() as tmp:
            fresh = write_all(Path(tmp))
            bad = [f.name for f in fresh if not filecmp.cmp(f, args.out / f.name, shallow=False)
                   ] if all((args.out / f.name).exists() for f in fresh) else ["(files missing)"]
        print("identical" if not bad else "differ: " + ", ".join(bad))
        return 1 if bad else 0
    for f in write_all(args.out):
        print(f"wrote {f}")
    return 0


README = """# Synthetic materials

Small synthetic gonioreflectometer data sets with known answers, for testing
fits.  Each `NAME.csv` is in the CSV sample format of `brdffit fit` (angles in
degrees, values and their sigma in 1/sr); `NAME.truth.json` beside it holds the
model, parameters, geometry, instrument settings, seed and brdffit version
that made it.  Every file is written by `make.py`, byte for byte:

    python data_synthetic/make.py            # rewrite them
    python data_synthetic/make.py --check    # verify them
    python data_synthetic/make.py --merl /tmp/red_plastic_merl.binary   # a MERL-format material

The MERL-format material (red_plastic's parameters on the full 90 x 90 x 180
MERL grid, 1% gain noise) is 35 MB and is therefore made on request rather
than committed.

| file | material | model | truth | geometry | instrument | seed |
|---|---|---|---|---|---|---|
{table}

Each material's parameters are well identified by its geometry: a
least-squares fit of its own model recovers them within their standard errors
(anisotropy needs samples out of the plane of incidence, hence the `gonio`
geometry of `brushed_metal`; the complex IOR of `sharp_metal` needs grazing
difference angles, hence the MERL grid, with random phi_h so that both
roughnesses are seen).  Angular jitter is propagated into sigma to first order
only: on very sharp lobes it also blurs the mean, so the sharp metal has none.
"""

if __name__ == "__main__":
    sys.exit(main())

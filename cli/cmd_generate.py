"""``brdffit generate``: synthetic gonioreflectometer samples and their truth file."""

from __future__ import annotations

#: geometry options of brdffit.synth, each a flag --theta-i-step ... (unset: the geometry's default)
GEOMETRY_OPTIONS = ("theta_i_step", "theta_i_max", "phi_i_step", "theta_o_step", "theta_o_max", "phi_o_step",
                    "n", "subsample", "positions", "rotate")
NOISE_FLAGS = {
    "gain": "relative standard deviation of the gain (0.02 = 2%%)",
    "floor": "additive noise floor, standard deviation in 1/sr",
    "shot": "photon shot noise: the value of one count in 1/sr (variance = shot * f)",
    "jitter": "angular jitter of both arms, degrees (standard deviation per axis)",
    "blind_cone": "half-angle in degrees of the blind cone about retro-reflection: no samples there",
    "saturation": "detector saturation in 1/sr: readings above are clipped",
    "outliers": "fraction of samples made outliers (off by a factor 2 to 10)",
}


def add_parser(sub):
    p = sub.add_parser(
        "generate", help="write synthetic gonioreflectometer samples (CSV or MERL) and FILE.truth.json",
        description="Sample a model as a gonioreflectometer would, with the chosen instrument effects. "
                    "Writes FILE.csv (or FILE.binary, MERL format) and FILE.truth.json; the same seed gives "
                    "the same bytes.")
    p.add_argument("--model", "-m", required=True, help="model name, or a sum such as lambert+ggx")
    p.add_argument("--param", "-p", action="append", default=[], metavar="NAME=VALUE",
                   help="parameter value; per channel as kd=0.8,0.1,0.1 (default: the model's default)")
    p.add_argument("--geometry", "-g", default="gonio", metavar="G",
                   help="inplane, gonio, hemisphere or merl (default gonio)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--output", "-o", required=True, metavar="FILE.csv", help="output file, .csv or .binary")
    p.add_argument("--channels", metavar="NAMES", help="channel names, comma-separated (default r,g,b for three)")
    p.add_argument("--digits", type=int, default=9, help="significant digits in the CSV (default 9; 17 is lossless)")
    p.add_argument("--max-memory", metavar="SIZE", help="refuse work that would need more memory (e.g. 4G; default: "
                   "what the machine has free)")
    g = p.add_argument_group("geometry options (each only for the geometries that have it)")
    g.add_argument("--theta-i-step", type=float, help="incidence step, degrees (inplane, gonio)")
    g.add_argument("--theta-i-max", type=float, help="largest incidence angle, degrees (inplane, gonio)")
    g.add_argument("--phi-i-step", type=float, help="sample rotation step, degrees; 0: none (gonio)")
    g.add_argument("--theta-o-step", type=float, help="detector polar step, degrees (inplane, gonio)")
    g.add_argument("--theta-o-max", type=float, help="largest detector angle, degrees (inplane, gonio)")
    g.add_argument("--phi-o-step", type=float, help="detector azimuth step, degrees (gonio)")
    g.add_argument("--n", type=int, help="number of sample pairs (hemisphere)")
    g.add_argument("--subsample", type=int, help="keep every k-th bin along each axis (merl)")
    g.add_argument("--positions", choices=("centre", "edge"), help="bin positions (merl)")
    g.add_argument("--rotate", action="store_true", default=None, help="random phi_h per sample (merl)")
    n = p.add_argument_group("instrument effects (all off by default)")
    for name, text in NOISE_FLAGS.items():
        n.add_argument("--" + name.replace("_", "-"), type=float, default=None, help=text)
    p.set_defaults(run=run)


def run(args):
    from pathlib import Path

    from brdffit import io, synth

    from .common import output_file

    out = Path(output_file(args.output, (".csv", ".binary"), "-o"))
    output_file(str(synth.truth_path(out)), (".json",), "-o (its truth file)")  # both before the work
    io.check_digits(args.digits)  # before the data are made
    options = {k: getattr(args, k) for k in GEOMETRY_OPTIONS if getattr(args, k) is not None}
    if out.suffix.lower() == ".binary" and (args.geometry != "merl" or options.get("rotate")):
        from brdffit.errors import BrdfError

        what = "--rotate" if args.geometry == "merl" else f"--geometry {args.geometry}"
        raise BrdfError(f"-o '{out}': a MERL file keeps samples on its own grid only, and reading it back would "
                        f"move those of {what}: write .csv, or use --geometry merl")
    noise = synth.Instrument(**{k: getattr(args, k) for k in NOISE_FLAGS if getattr(args, k) is not None})
    channels = [c.strip() for c in args.channels.split(",")] if args.channels else None
    samples, truth = synth.generate(args.model, args.param, args.geometry, args.seed, noise,
                                    channels=channels, max_memory=args.max_memory, **options)
    path, tpath = synth.write_generated(out, samples, truth, digits=args.digits)
    print(f"wrote {samples.n} samples x {samples.n_channels} channels to {path} and the truth to {tpath}")
    return 0

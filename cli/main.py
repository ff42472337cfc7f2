"""``brdffit``: parse, call one library function, turn library errors into one line and exit 2.

Subcommands live in their own modules, imported when their command runs.  The
library's messages name values and parameters; here an option's library name
(``starts``) becomes its flag (``--starts``).
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys

#: subcommand -> module of this package defining ``add_parser(subparsers)`` and ``run(args)``
COMMANDS = {
    "models": ".cmd_models",
    "eval": ".cmd_models",
    "generate": ".cmd_generate",
    "fit": ".cmd_fit",
    "plot": ".cmd_plot",
    "render": ".cmd_render",
    "bench": ".cmd_bench",
    "stress": ".cmd_stress",
    "export": ".cmd_export",
    "plan": ".cmd_plan",
}


EXAMPLES = """examples:
  brdffit models                                           every model, its parameters and citation
  brdffit fit data_synthetic/red_plastic.csv --model cook_torrance,ggx -o fit.json
  brdffit render fit.json --compare -o preview.png         the fitted models side by side
  brdffit fit data_synthetic/matte_clay.csv --model oren_nayar --mcmc -o clay.json
  brdffit plot clay.json --kind corner -o corner.png
  brdffit export fit.json --format gltf -o material.glb    also mitsuba, mtlx, arviz
  brdffit generate --model ggx --geometry gonio -o scan.csv
  brdffit plan scan.csv --model ggx --instrument data_synthetic/instruments/gonio.json -n 8 -o next.csv

'brdffit COMMAND --help' describes each command and its options."""


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line and exit with status 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> Parser:
    parser = Parser(prog="brdffit", description="Fit, sample and preview analytic BRDF models.",
                    formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EXAMPLES)
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    for modname in dict.fromkeys(COMMANDS.values()):
        importlib.import_module(modname, __package__).add_parser(sub)
    return parser


#: library options whose flag is not the plain spelling of their name
FLAGS = {"radians=True": "--radians", "radians=False": "--degrees", "samples_path": "--samples"}


def flag(option: str) -> str:
    """The command-line flag of a library option name: ``max_steps`` -> ``--max-steps``."""
    return FLAGS.get(option) or "--" + option.replace("_", "-")


def message(e: Exception) -> str:
    """One line for a library error or an OS error, options named by their flags."""
    from brdffit.errors import BrdfError

    if isinstance(e, BrdfError) and (e.option is not None or e.also):
        return " ".join(e.named(flag(e.option) if e.option else "", flag).split())
    if isinstance(e, OSError) and e.filename:
        return f"{e.filename}: {e.strerror}"
    return " ".join(str(e).split())


class Terminated(SystemExit):
    """SIGTERM as an exception: every atomic write in flight removes its temporary file on the way out."""


def _terminate(signum, frame):
    raise Terminated(128 + signum)


#: a value that starts with '-' and is not a flag (no flag starts with a digit): a negative number or list of
#: numbers (-1,0,3; -.5; -2e3), or a negative size (-5G), which the option's own check then refuses by name
_NEGATIVE = re.compile(r"^-(\d|\.\d)\S*$")


def values_of_flags(argv: list[str]) -> list[str]:
    """``--eye -1,0,3`` as ``--eye=-1,0,3`` (and ``-p -1`` as ``-p-1``): argparse reads a token that starts
    with '-' and is not a plain negative number as a flag, so negative coordinates would fail as "expected one
    argument".  Nothing after ``--`` is touched."""
    cut = argv.index("--") if "--" in argv else len(argv)
    out: list[str] = []
    for tok in argv[:cut]:
        prev = out[-1] if out else ""
        if _NEGATIVE.match(tok) and prev.startswith("--") and len(prev) > 2 and "=" not in prev:
            out[-1] = f"{prev}={tok}"
        elif _NEGATIVE.match(tok) and re.fullmatch(r"-[A-Za-z]", prev):
            out[-1] = prev + tok
        else:
            out.append(tok)
    return out + argv[cut:]


def main(argv=None) -> int:
    import signal

    from .common import show_warnings

    parser = build_parser()
    args = parser.parse_args(values_of_flags(list(sys.argv[1:] if argv is None else argv)))
    if args.command:
        show_warnings(args.command)
    try:
        signal.signal(signal.SIGTERM, _terminate)
    except ValueError:  # not the main thread (an embedding application): leave its handlers alone
        pass
    if args.version:
        from brdffit import __version__

        print(__version__)
        return 0
    if not args.command:
        parser.print_help()
        return 2
    try:
        return int(args.run(args) or 0)
    except BrokenPipeError:  # output piped into `head`: not an error of ours
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:
        print("brdffit: interrupted", file=sys.stderr)
        return 130
    except Terminated as e:
        print("brdffit: terminated", file=sys.stderr)
        return int(e.code)
    except Exception as e:  # noqa: BLE001 - the one place library errors become messages
        from brdffit.errors import BrdfError

        if isinstance(e, (BrdfError, OSError)):
            print(f"brdffit {args.command}: error: {message(e)}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())

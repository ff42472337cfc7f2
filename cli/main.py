"""``brdffit``: parse, call one library function, turn library errors into one line and exit 2.

Subcommands live in their own modules and import the library lazily, so that
``brdffit --help`` and argument errors answer without loading JAX.
"""

from __future__ import annotations

import argparse
import importlib
import sys

#: subcommand -> module in this package defining ``add_parser(subparsers)`` and ``run(args)``
COMMANDS = {
    "models": "cli.cmd_models",
    "eval": "cli.cmd_models",
    "generate": "cli.cmd_generate",
    "fit": "cli.cmd_fit",
    "plot": "cli.cmd_plot",
    "render": "cli.cmd_render",
    "bench": "cli.cmd_bench",
    "stress": "cli.cmd_stress",
}


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line and exit with status 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> Parser:
    parser = Parser(prog="brdffit", description="Fit, sample and preview analytic BRDF models.")
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    done = set()
    for name, modname in COMMANDS.items():
        if modname in done:
            continue
        try:
            mod = importlib.import_module(modname)
        except ModuleNotFoundError as e:
            if e.name == modname:
                continue  # a subcommand not built yet
            raise
        mod.add_parser(sub)
        done.add(modname)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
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
    except Exception as e:  # noqa: BLE001 - the one place library errors become messages
        from brdffit.errors import BrdfError

        if isinstance(e, (BrdfError, OSError)):
            msg = str(e) if not isinstance(e, OSError) or not e.filename else f"{e.filename}: {e.strerror}"
            print(f"brdffit {args.command}: error: {msg}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())

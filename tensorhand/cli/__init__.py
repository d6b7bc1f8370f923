"""The ``tensorhand`` command line. Each subcommand lives in its own module
with a ``register(subparsers)`` function that adds its parser and sets
``func`` (called with the parsed args, returns an exit code)."""

from __future__ import annotations

import argparse
import importlib
import sys

from ..errors import TensorhandError

#: Subcommand modules, in the order ``tensorhand --help`` lists them.
SUBCOMMAND_MODULES = [
    "tensorhand.cli.angles",
    "tensorhand.cli.intercalibrate",
    "tensorhand.cli.refine",
    "tensorhand.cli.simulate",
    "tensorhand.cli.demo",
    "tensorhand.cli.process",
    "tensorhand.cli.calibrate_intrinsics",
    "tensorhand.cli.print_markers",
    "tensorhand.cli.print_board",
    "tensorhand.cli.render",
]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tensorhand", description=__import__("tensorhand").__doc__.splitlines()[0])
    p.add_argument("--version", action="version", version=f"tensorhand {__import__('tensorhand').__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except TensorhandError as e:
        print(f"tensorhand {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"tensorhand {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

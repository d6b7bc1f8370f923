"""The ``tensorhand`` command line. Each subcommand lives in its own module
with a ``register(subparsers)`` function that adds its parser and sets
``func`` (called with the parsed args, returns an exit code).

Exit codes: 0 success; 2 bad input (an argument the parser refuses, a
:class:`~tensorhand.errors.TensorhandError` such as ``InputError``, or a run
whose outcome checks failed, :class:`~tensorhand.problems.OutcomeError`), with
a message naming the file, key, camera or option; 1 an internal error: one
line on stderr saying what failed and where the full traceback was saved
(``tensorhand-crash-*.log`` in the system's temporary folder), the traceback
itself only with ``--debug`` or ``TENSORHAND_DEBUG=1``; 130 interrupted.
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import os
import sys
import tempfile
import traceback
from typing import Iterable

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
    "tensorhand.cli.report",
    "tensorhand.cli.compare",
    "tensorhand.cli.export",
    "tensorhand.cli.batch",
]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tensorhand", description=__import__("tensorhand").__doc__.splitlines()[0])
    p.add_argument("--version", action="version", version=f"tensorhand {__import__('tensorhand').__version__}")
    p.add_argument("--debug", action="store_true",
                   help="show the full traceback of an internal error (also: TENSORHAND_DEBUG=1)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMAND_MODULES:
        importlib.import_module(name).register(sub)
    for sp in sub.choices.values():  # also after the command: tensorhand process ... --debug
        if "--debug" not in sp._option_string_actions:
            sp.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
    return p


def print_problems(command: str, problems: Iterable, file=None) -> None:
    """Print each problem of a run once: ``  problem [stage]: message`` (``error`` for fatal ones)."""
    for p in problems:
        d = p if isinstance(p, dict) else p.to_dict()
        kind = "error" if d.get("fatal") else "problem"
        print(f"  {kind} [{d['stage']}]: {d['message']}", file=file or sys.stdout)


def _save_crash(argv: list[str] | None, text: str) -> str:
    """Write an internal error's traceback to a log file; returns its path (or a note when that fails too)."""
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    try:
        fd, path = tempfile.mkstemp(prefix=f"tensorhand-crash-{stamp}-", suffix=".log")
        with os.fdopen(fd, "w") as f:
            f.write(f"tensorhand {' '.join(sys.argv[1:] if argv is None else argv)}\n\n{text}")
        return path
    except OSError as e:  # pragma: no cover - no writable temporary folder
        return f"(not saved: {e})"


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse: --help/--version (0) or a refused argument (2, message printed)
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from ..problems import OutcomeError

    debug = args.debug or os.environ.get("TENSORHAND_DEBUG", "") not in ("", "0")
    try:
        return int(args.func(args) or 0)
    except OutcomeError as e:
        print_problems(args.command, [p for p in e.problems if not p.fatal])
        for p in e.fatal:
            print(f"tensorhand {args.command}: error: {p.message}", file=sys.stderr)
        print(f"tensorhand {args.command}: nothing was written; the previous outputs are unchanged"
              + (" (--allow-partial writes this result anyway)" if e.allow_partial_helps else ""), file=sys.stderr)
        return 2
    except TensorhandError as e:
        print(f"tensorhand {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"tensorhand {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # an internal error: one line, the traceback in a file
        if debug:
            raise
        path = _save_crash(argv, traceback.format_exc())
        first = (str(e).strip().splitlines() or [""])[0][:300]
        print(f"tensorhand {args.command}: internal error: {type(e).__name__}: {first} — the full traceback "
              f"is in {path} (run with --debug or TENSORHAND_DEBUG=1 to show it); please report it",
              file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""The ``afm`` command line. Each sub-command lives in its own module.

Exit status: 0 success; 1 the job ran but its result misses a specification
(e.g. a design that does not meet its specs); 2 bad input (a message names
the problem, no traceback).
"""

from __future__ import annotations

import argparse
import re
import sys
from collections.abc import Mapping
from pathlib import Path

import afm.blas_threads  # noqa: F401  (first: before anything imports numpy)
from afm.errors import AFMError

EXIT_OK, EXIT_SPECS_UNMET, EXIT_BAD_INPUT = 0, 1, 2


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse's own errors also exit 2, without usage noise
        self.print_usage(sys.stderr)
        print(f"afm: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_BAD_INPUT)


def check_output_file(path: Path | None) -> None:
    """Refuse an output file whose folder does not exist (before any work is done), or that is a folder."""
    if path is None:
        return
    if not path.parent.exists():
        raise AFMError(f"output folder {path.parent} does not exist")
    if path.is_dir():
        raise AFMError(f"--out {path} is a folder; give the file to write")


def in_option_names(message: str, options: Mapping[str, str]) -> str:
    """``message`` with each field name of ``options`` replaced by the option that gave it.

    The schemas' messages name their fields (``range_m``); a command-line user gave an option (``--range``).

    Examples
    --------
    >>> in_option_names("reduce range_m 1000 nm; range_ms stays", {"range_m": "--range"})
    'reduce --range 1000 nm; range_ms stays'
    """
    if not options:
        return message
    fields = re.compile(r"(?<![\w.-])(" + "|".join(map(re.escape, options)) + r")(?!\w)")
    return fields.sub(lambda m: options[m.group(1)], message)


def build_parser() -> argparse.ArgumentParser:
    from afm.cli import dashboard, design, emulator, identify, robustness, serve, simulate, ui

    parser = _Parser(prog="afm", description="Robust hybrid control of an AFM Z actuator.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for module in (design, simulate, robustness, identify, serve, emulator, ui, dashboard):
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except AFMError as exc:
        print(f"afm {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"afm {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())

"""The ``poseflex`` command line: one subcommand, one library call.

Arguments are parsed before any heavy import. Each command module exposes
``register(top, groups)``, where ``top`` is the top-level subparsers object and ``groups`` maps
``simulate``/``estimate``/``evaluate``/``train`` to their own subparsers; a handler is set with
``parser.set_defaults(func=...)`` and imports what it needs when it runs.

Exit status (SPEC section 6): 0 on success, 2 for bad usage or an unreadable input, with one
line on standard error naming the file and the problem.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .._version import __version__

# Modules that add commands; each has register(top, groups).
COMMAND_MODULES = (
    "poseflex_classic.cli._flex",
    "poseflex_classic.cli._markers",
    "poseflex_classic.cli._cnn",
    "poseflex_classic.cli._bench",
    "poseflex_classic.cli._segment",
    "calib._cli",
)

GROUPS = {
    "simulate": "render a synthetic dataset with ground truth",
    "estimate": "estimate poses from a dataset",
    "evaluate": "compare estimates with ground truth",
    "train": "train a learned baseline",
}


from ..errors import InputError, UsageError  # noqa: E402 (re-exported: commands raise these)

#: what the command line reports as the caller's mistake: one line, exit status 2
CALLER_ERRORS = (UsageError, InputError, FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="poseflex",
        description="Classical pose estimation of robot arms from images, and camera calibration.",
    )
    parser.add_argument("--version", action="version", version=f"poseflex-classic {__version__}")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an internal error")
    top = parser.add_subparsers(dest="command", metavar="COMMAND")
    top.required = True
    groups = {}
    for name, help_text in GROUPS.items():
        p = top.add_parser(name, help=help_text, description=help_text)
        sub = p.add_subparsers(dest="kind", metavar="KIND")
        sub.required = True
        groups[name] = sub
    for module in COMMAND_MODULES:
        importlib.import_module(module).register(top, groups)
    for name, sub in groups.items():
        if not sub.choices:  # a group nothing registered into yet
            top._name_parser_map.pop(name, None)
            top._choices_actions = [a for a in top._choices_actions if a.dest != name]
    return parser


def error_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    try:
        return int(args.func(args) or 0)
    except CALLER_ERRORS as exc:
        if args.debug:
            raise
        print(f"poseflex: error: {error_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("poseflex: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except Exception as exc:  # a bug, not the caller's mistake: one line, exit 1
        if args.debug:
            raise
        print(
            f"poseflex: internal error: {type(exc).__name__}: {error_line(exc)} (run with --debug for the traceback)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

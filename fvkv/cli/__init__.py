"""The ``fvkv`` command line: one sub-command per module of this package, each registered by ``add_parser``.

The command modules hold argparse and a ``run`` function that calls the library; their heavy imports (the
models, open3d, matplotlib, the caches) happen inside ``run``, so ``fvkv --help`` stays light and imports
neither triton nor CUDA. The flags they share come from :mod:`fvkv.cli.options`.

A user error ends a command with one line on stderr, ``fvkv COMMAND: error: ...``, and exit status 2, never a
traceback or a usage block: argparse's own refusals are one line (:mod:`fvkv.cli._errors`), and :func:`main`
turns the errors the library raises for
bad input (``ValueError``, ``TypeError``, ``RuntimeError``, ``OSError``, ``ImportError``: each names what it
rejects) and a command's ``SystemExit(message)`` into that line. ``FVKV_TRACEBACK=1`` shows the traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from fvkv.cli._errors import one_line_errors_everywhere

#: Modules whose ``add_parser(subparsers)`` registers a sub-command, in the order ``--help`` lists them.
SUBCOMMANDS = (
    "fvkv.cli.demo",
    "fvkv.cli.diagnose",
    "fvkv.cli.drift",
    "fvkv.cli.stream",
    "fvkv.cli.serve",
    "fvkv.cli.eval",
)


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every sub-command."""
    parser = argparse.ArgumentParser(
        prog="fvkv",
        description="Bounded frame-level KV memory for streaming 3D vision transformers.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMANDS:
        importlib.import_module(name).add_parser(subparsers)
    one_line_errors_everywhere(parser)  # argparse's refusals too: one line each, not usage + error
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``fvkv`` console script (and of ``python -m fvkv``)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as err:  # --help, or a usage error already printed as one line
        return err.code if isinstance(err.code, int) else 2
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    command = f"{parser.prog} {args.command}"
    try:
        return int(args.func(args) or 0)
    except SystemExit as err:
        if isinstance(err.code, str):  # a command's one-line refusal
            return _user_error(command, err.code)
        if isinstance(err.code, int):  # a refusal already printed as one line (fvkv.cli._errors.usage_error)
            return err.code
        raise
    except KeyboardInterrupt:
        print(f"{command}: interrupted", file=sys.stderr)
        return 130
    except (ValueError, TypeError, RuntimeError, OSError, ImportError) as err:
        if isinstance(err, _NOT_USER_ERRORS) or os.environ.get("FVKV_TRACEBACK", "") not in ("", "0"):
            raise
        message = str(err) or type(err).__name__
        return _user_error(command, f"{message} (FVKV_TRACEBACK=1 shows where)")


#: Subclasses of the caught errors that are never a user's mistake: they keep their traceback.
_NOT_USER_ERRORS = (NotImplementedError, RecursionError, AssertionError)


def _user_error(command: str, message: str) -> int:
    """Print ``message`` as one ``COMMAND: error: ...`` line on stderr; return argparse's usage status."""
    text = " ".join(message.split())  # one line, whatever the message held
    head, sep, rest = text.partition(": ")
    if sep and head.startswith(command):  # the message already names the command (``fvkv eval pose: ...``)
        command, text = head, rest
    print(f"{command}: error: {text}", file=sys.stderr)
    return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

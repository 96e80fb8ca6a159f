"""One line per user error on the command line: ``fvkv COMMAND: error: ...`` on stderr, exit status 2.

argparse's own refusals (a bad type or choice, a missing or unknown argument) print the whole usage first;
:func:`one_line_errors` makes a parser print only the line, which names ``--help`` for the rest.
:func:`fvkv.cli.build_parser` applies it to every parser of the command, sub-commands of sub-commands too.
"""

from __future__ import annotations

import argparse
import sys
from typing import NoReturn


def usage_error(command: str, message) -> NoReturn:
    """Print ``fvkv <command>: error: <message>`` as one line on stderr and exit with status 2.

    ``command`` is the sub-command's path (``"drift"``, ``"eval pose"``; ``""`` for ``fvkv`` itself).
    """
    prog = f"fvkv {command}".strip()
    text = " ".join(str(message).split())
    for prefix in (f"{prog}: error: ", f"{prog}: "):  # a message that already names the command keeps its words
        if text.startswith(prefix):
            text = text[len(prefix) :]
            break
    print(f"{prog}: error: {text}", file=sys.stderr)
    raise SystemExit(2)


def one_line_errors(parser: argparse.ArgumentParser, command: str) -> argparse.ArgumentParser:
    """Make ``parser`` report a bad command line as one line on stderr (status 2), not usage + error.

    Covers argparse's own errors (a bad type or choice, a missing value) and arguments it does not know,
    which the top-level parser would otherwise report with its usage.
    """

    def error(message: str) -> NoReturn:
        usage_error(command, f"{message} (see {f'fvkv {command}'.strip()} --help)")

    parse_known_args = parser.parse_known_args

    def strict_parse_known_args(args=None, namespace=None):
        namespace, extras = parse_known_args(args, namespace)
        if extras:
            error(f"unrecognized arguments: {' '.join(extras)}")
        return namespace, extras

    parser.error = error
    parser.parse_known_args = strict_parse_known_args
    return parser


def one_line_errors_everywhere(parser: argparse.ArgumentParser, command: str = "") -> None:
    """:func:`one_line_errors` on ``parser`` and on every sub-command parser below it."""
    one_line_errors(parser, command)
    for action in parser._actions:  # argparse keeps sub-commands as one _SubParsersAction among the actions
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                one_line_errors_everywhere(sub, f"{command} {name}".strip())

"""The ``fvkv`` command line: one sub-command per module of this package, each registered by ``add_parser``.

The command modules hold argparse and a ``run`` function that calls the library; their heavy imports (the
models, open3d, matplotlib, the caches) happen inside ``run``, so ``fvkv --help`` stays light and imports
neither triton nor CUDA. The flags they share come from :mod:`fvkv.cli.options`.
"""

from __future__ import annotations

import argparse
import importlib
import sys

#: Modules whose ``add_parser(subparsers)`` registers a sub-command, in the order ``--help`` lists them.
SUBCOMMANDS = (
    "fvkv.cli.demo",
    "fvkv.cli.diagnose",
    "fvkv.cli.drift",
    "fvkv.cli.stream",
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
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``fvkv`` console script (and of ``python -m fvkv``)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    return int(args.func(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

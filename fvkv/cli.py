"""The ``fvkv`` command line: one sub-command per module, each registered by an ``add_parser`` function.

Each sub-command module keeps its heavy imports (torch models, open3d, matplotlib) inside the function
that runs it, so ``fvkv --help`` and ``fvkv demo --help`` stay fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# (module, attribute): modules whose ``add_parser(subparsers)`` registers a sub-command.
_SUBCOMMANDS = (
    "fvkv.demo",
    "fvkv.diagnose",
    "fvkv.integrations.stream_cli",
    "fvkv.eval.cli",
)


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every sub-command that is installed."""
    parser = argparse.ArgumentParser(
        prog="fvkv",
        description="Bounded frame-level KV memory for streaming 3D vision transformers.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _SUBCOMMANDS:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as err:
            # A sub-command module that is not written yet is simply absent; a missing dependency
            # *inside* an existing module is a real error and must surface.
            if err.name != name:
                raise
            continue
        module.add_parser(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``fvkv`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    return int(args.func(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

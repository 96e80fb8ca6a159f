"""``fvkv serve --checkpoint PATH --lanes 8 [--port 8765]``: StreamVGGT sessions over WebSockets, one lane each.

Listens on the loopback address by default. Any other ``--host`` needs a token (``--token``, or the environment
variable ``FVKV_SERVE_TOKEN``), which every client then sends as ``Authorization: Bearer TOKEN``; a token given
on loopback is required there too. A session takes a free lane; when every lane is busy it waits in a queue of
``--max-waiting`` sessions (its client is told its place) or is refused. A client that sends faster than its lane
runs loses its oldest waiting frame (drop-oldest, ``--queue-frames`` deep), counted in every result; frames past
``--max-fps`` are dropped and counted too. ``/health`` and ``/metrics`` (Prometheus text) report lanes busy,
frames/s, the queue and memory. The wire protocol is docs/serve.md; the Python client is ``fvkv.serve.Client``,
and ``fvkv stream INPUT --server URL`` streams a folder, a video or a camera to a server.

``--random-weights --model-size tiny`` serves a 2-block StreamVGGT with random weights on 70-pixel-wide frames:
a server on a CPU in seconds, for trying the protocol.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from fvkv.cli.options import add_device_argument, add_retention_arguments, int_at_least, resolve_device

#: The environment variable a token may come from (so that it stays out of the process list).
TOKEN_ENV = "FVKV_SERVE_TOKEN"


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return value


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``fvkv serve``."""
    p = subparsers.add_parser(
        "serve",
        help="serve StreamVGGT sessions over WebSockets, one lane of a batched step each",
        description=__doc__,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    model = p.add_mutually_exclusive_group()
    model.add_argument("--checkpoint", type=Path, default=None, help="StreamVGGT checkpoint (torch state dict)")
    model.add_argument(
        "--random-weights",
        action="store_true",
        help="a StreamVGGT with random weights (try the server without weights)",
    )
    p.add_argument(
        "--model-size", choices=("full", "tiny"), default="full",
        help="with --random-weights: StreamVGGT's architecture, or a 2-block model on 70-pixel-wide frames",
    )  # fmt: skip
    p.add_argument("--lanes", type=int_at_least(1), default=8, help="sessions served at once (the step's batch)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (not loopback: --token is required)")
    p.add_argument("--port", type=int_at_least(0), default=8765, help="port (0: any free port, printed)")
    p.add_argument("--token", default=None, help=f"token every client must send (default: ${TOKEN_ENV})")
    p.add_argument("--max-waiting", type=int_at_least(0), default=8, help="sessions that may wait for a lane")
    p.add_argument("--queue-frames", type=int_at_least(1), default=2, help="frames a session's inbox holds")
    p.add_argument("--max-fps", type=_positive_float, default=60.0, help="frames per second a session may send")
    p.add_argument("--max-frame-bytes", type=int_at_least(1), default=8 * 1024 * 1024, help="largest frame message")
    p.add_argument("--session-timeout", type=_positive_float, default=60.0, help="idle seconds before a session ends")
    p.add_argument("--wait-timeout", type=_positive_float, default=60.0, help="seconds a session may wait for a lane")
    add_retention_arguments(p, frame_policies_only=True)
    add_device_argument(p)
    p.add_argument("--cuda-graph", action="store_true", help="replay the lane step as CUDA graphs (CUDA only)")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``fvkv serve`` until interrupted."""
    from fvkv.cli.options import retention_from_args
    from fvkv.cli.stream import _build_model, _check_checkpoint, _check_random_weights

    retention = retention_from_args(args, command="serve")
    if retention.is_unbounded:
        raise SystemExit("fvkv serve: a server's streams have no known length: drop --unbounded")
    if args.checkpoint is None and not args.random_weights:
        raise SystemExit("fvkv serve: give --checkpoint PATH (StreamVGGT's weights), or --random-weights to try it")
    if args.model_size != "full" and not args.random_weights:
        raise SystemExit("fvkv serve: --model-size applies to --random-weights only (a checkpoint fixes the model)")
    if args.checkpoint is not None and not args.checkpoint.is_file():
        raise SystemExit(f"fvkv serve: checkpoint not found: {args.checkpoint}")
    from fvkv.serve.server import ServeOptions

    try:
        options = ServeOptions(
            host=args.host, port=args.port, token=args.token or os.environ.get(TOKEN_ENV) or None,
            max_waiting=args.max_waiting, queue_frames=args.queue_frames, max_fps=args.max_fps,
            max_frame_bytes=args.max_frame_bytes, session_timeout_s=args.session_timeout,
            wait_timeout_s=args.wait_timeout,
        )  # fmt: skip
    except ValueError as err:
        raise SystemExit(f"fvkv serve: {err}") from None
    try:
        import starlette  # noqa: F401
        import uvicorn  # noqa: F401
    except ImportError as err:
        raise SystemExit(f"fvkv serve: {err.name} is not installed: pip install 'fvkv[serve]'") from None
    device = resolve_device(args.device, command="serve")
    if args.random_weights:
        _check_random_weights()
    else:
        _check_checkpoint(args)
    model = _build_model(args, device, retention.seed)
    from fvkv.serve.build import build_server, frame_preparer

    tiny = args.random_weights and args.model_size == "tiny"
    server = build_server(
        model, lanes=args.lanes, options=options, prepare=frame_preparer("tiny" if tiny else None), device=device,
        cuda_graph=args.cuda_graph, retention=retention,
    )  # fmt: skip

    def ready(url: str) -> None:
        auth = "token required" if options.token else "no token (loopback)"
        print(f"fvkv serve: listening on {url} ({args.lanes} lanes, {auth})", flush=True)

    try:
        server.run(on_ready=ready)
    except OSError as err:
        raise SystemExit(f"fvkv serve: cannot listen on {args.host}:{args.port}: {err.strerror or err}") from None
    print("fvkv serve: stopped", file=sys.stderr)
    return 0

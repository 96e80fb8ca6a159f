"""``fvkv stream INPUT --server URL``: stream one input to a running ``fvkv serve`` and write its results.

Writes what a local ``fvkv stream`` writes but the point cloud (the server sends depth, not points): per-frame
``depth/NNNNNN.npy`` and ``conf/NNNNNN.npy`` (float32 [H, W], decoded from the lossless ``f32`` encoding), the
trajectory ``poses_tum.txt`` and ``log.json`` (per frame: the server's latency, what the memory holds, the drop
counts), each file whole or absent; ``--view`` shows the session live from its depth maps.
"""

from __future__ import annotations

import argparse
import os
import time

#: The environment variable the token may come from (as for ``fvkv serve``).
TOKEN_ENV = "FVKV_SERVE_TOKEN"


def check_server_args(args: argparse.Namespace) -> None:
    """Refuse, in one line, what ``--server`` cannot do (before anything is opened)."""
    if not args.server.startswith(("ws://", "wss://")):
        raise SystemExit(f"fvkv stream: --server must be ws://HOST:PORT, got {args.server!r}")
    if args.checkpoint is not None or args.random_weights:
        raise SystemExit("fvkv stream: --server runs the model on the server: drop --checkpoint/--random-weights")
    if len(args.input) != 1 or args.lanes is not None:
        raise SystemExit("fvkv stream: --server streams one INPUT (a session); run one command per input")
    if "glb" in (args.export or ()):
        raise SystemExit("fvkv stream: --export glb needs the point cloud, which --server does not receive")


def run_server(args: argparse.Namespace, *, read_frames, is_run_output, check_input) -> int:
    """Stream ``args.input[0]`` to ``args.server``; returns the exit status.

    ``read_frames(path, args, images)``, ``is_run_output(path)`` and ``check_input(path, args)`` are
    ``fvkv stream``'s own input reader and checks (:mod:`fvkv.cli.stream` passes them).
    """
    import numpy as np

    from fvkv._files import save_npy, write_json
    from fvkv.cli._out import check_fresh, check_writable, clear
    from fvkv.serve.client import Client
    from fvkv.view.cli import StreamView

    check_server_args(args)
    StreamView.check_args(args)
    path, out = args.input[0], args.out
    check_input(path, args)
    check_writable(args.out, command="stream")
    check_fresh(out, overwrite=args.overwrite, command="stream", is_output=is_run_output)
    if args.overwrite:
        clear(out)
    client = Client(args.server, token=args.token or os.environ.get(TOKEN_ENV) or None)
    view = StreamView.from_args(args)
    log, poses, image_hw = [], [], None

    def write_log(**facts) -> None:
        write_json(out / "log.json", {"input": str(path), "server": args.server, **facts, "per_frame": log}, indent=1)

    with view:
        write_log(complete=False, status="running", frames=0)
        images: dict[int, object] = {}
        try:
            with client.session(depth="f32") as session:
                sent = iter(_numbered(read_frames(path, args, []), images))
                for result in session.stream(sent):
                    for seq in [s for s in images if s < result.seq]:
                        images.pop(seq)  # dropped by the server
                    image = images.pop(result.seq, None)
                    i = result.frame
                    save_npy(out / "depth" / f"{i:06d}.npy", result.depth)
                    save_npy(out / "conf" / f"{i:06d}.npy", result.depth_conf)
                    poses.append(result.pose_enc)
                    image_hw = result.depth.shape
                    view.on_result(result.as_stream_output(), image)
                    log.append(
                        {
                            "frame": i,
                            "seq": result.seq,
                            "server_ms": result.server_ms,
                            "memory": result.memory,
                            "dropped": result.dropped,
                        }  # fmt: skip
                    )
            if not poses:
                raise SystemExit(f"fvkv stream: no frames in {path}")
            from fvkv.eval.pose import pose_enc_to_c2w
            from fvkv.eval.tum import write_tum

            c2w, K = pose_enc_to_c2w(np.stack(poses), image_hw)
            write_tum(out / "poses_tum.txt", [r["seq"] * args.stride for r in log], c2w)
            view.finish(out, np.zeros((0, 3)), np.zeros((0, 3), np.uint8), c2w, K, image_hw)
        except BaseException as err:
            text = " ".join(str(err).split()) or type(err).__name__
            write_log(complete=False, status="failed", error=text, frames=len(log))
            raise
    write_log(complete=True, status="complete", frames=len(log), dropped=log[-1]["dropped"], at=time.time())
    print(f"wrote {len(log)} frames to {out} (depth/, conf/, poses_tum.txt, log.json) from {args.server}")
    return 0


def _numbered(frames, images: dict):
    """Each frame, remembered by its send number (the client numbers frames from 0) for the view's colours."""
    for seq, frame in enumerate(frames):
        images[seq] = frame
        yield frame

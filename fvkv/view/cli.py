"""The ``--view`` and ``--export`` options of ``fvkv stream``, and the hooks its frame loop calls.

``fvkv stream`` calls :func:`add_view_arguments` on its parser, opens a :class:`StreamView` from the parsed
arguments, calls :meth:`StreamView.on_result` per frame and :meth:`StreamView.finish` at the end. Without
``--view`` or ``--export glb`` every hook does nothing and nothing of viser or trimesh is imported. ``--export
colmap`` is written by ``fvkv stream`` itself (:mod:`fvkv.cli._colmap`): it needs the pixels of the points.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

EXPORT_FORMATS = ("ply", "glb", "colmap")


def export_formats(text: str) -> list[str]:
    """An argparse ``type``: one format or several separated by commas (``glb,colmap``), each known."""
    names = [name.strip() for name in text.split(",")]
    bad = [name for name in names if name not in EXPORT_FORMATS]
    if bad:
        raise argparse.ArgumentTypeError(
            f"invalid choice: {bad[0]!r} (choose from {', '.join(EXPORT_FORMATS)}; several: comma-separated)"
        )
    return names


def add_view_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--view``, ``--view-host``, ``--view-port``, ``--view-points``, ``--view-linger``, ``--export`` and
    ``--colmap-frames``."""
    g = parser.add_argument_group("live view and export (the view extra: pip install -e '.[view]')")
    g.add_argument("--view", action="store_true", help="show the stream live in the browser (viser)")
    g.add_argument("--view-host", default="127.0.0.1", help="address the view is served on (0.0.0.0: every one)")
    g.add_argument("--view-port", type=int, default=8080, help="port of the view's page")
    g.add_argument("--view-points", type=int, default=200_000, help="most points of the live fused cloud")
    g.add_argument(
        "--view-linger",
        type=float,
        default=None,
        help="seconds the page stays up after the stream ends (default: until Ctrl-C)",
    )
    g.add_argument(
        "--export",
        action="extend",
        type=export_formats,
        default=None,
        metavar="FORMATS",
        help="formats of the result, comma-separated or repeated: glb adds points.glb with the cameras (trimesh), "
        "colmap a COLMAP scene in colmap/ (images/, sparse/0/ as text and binary); PLY is always written",
    )
    g.add_argument(
        "--colmap-frames",
        choices=("all", "retained"),
        default="all",
        help="the frames --export colmap writes: every frame, or those the bounded memory holds at the end",
    )


class StreamView:
    """What ``--view`` and ``--export`` do during ``fvkv stream`` (every method is a no-op without them).

    Parameters
    ----------
    viewer : Viewer or None
    export : tuple of str
        Formats asked with ``--export``.
    linger : float or None
        Seconds the page stays up after :meth:`finish` (None: until Ctrl-C).
    cache : FrameKVCache or adapter handle, optional
        Read for the frames the memory holds; pass ``apply_fvkv_to_streamvggt``'s handle before the stream
        starts (it creates its cache at the first frame).
    """

    def __init__(self, viewer=None, export=(), linger: float | None = 0.0, cache=None, command: str = "stream"):
        self.viewer = viewer
        self.export = tuple(export)
        self.linger = linger
        self.cache = cache
        self.command = command
        self._roles: dict[int, str] = {}

    @staticmethod
    def check_args(args: argparse.Namespace, command: str = "stream") -> None:
        """Raise SystemExit (one line) on a bad view or export option, or a missing extra; opens nothing."""
        from fvkv._optional import OptionalDependencyError, optional_import

        if not 0 < args.view_port < 65536:
            raise SystemExit(f"fvkv {command}: --view-port must be in 1..65535, got {args.view_port}")
        if args.view_points < 1:
            raise SystemExit(f"fvkv {command}: --view-points must be >= 1, got {args.view_points}")
        if args.view_linger is not None and args.view_linger < 0:
            raise SystemExit(f"fvkv {command}: --view-linger must be >= 0 seconds, got {args.view_linger}")
        if args.colmap_frames != "all" and "colmap" not in (args.export or ()):
            raise SystemExit(f"fvkv {command}: --colmap-frames applies to --export colmap, which is not asked")
        try:
            if "glb" in (args.export or ()):
                optional_import("trimesh", "view")
        except OptionalDependencyError as err:
            raise SystemExit(f"fvkv {command}: {err}") from None

    @classmethod
    def from_args(cls, args: argparse.Namespace, cache=None, command: str = "stream") -> StreamView:
        """Open the viewer if ``--view`` was given (prints its address); raise SystemExit on a bad option."""
        from fvkv._optional import OptionalDependencyError

        export = tuple(dict.fromkeys(args.export or ()))
        cls.check_args(args, command)
        try:
            viewer = None
            if args.view:
                from fvkv.view.viewer import Viewer

                viewer = Viewer(host=args.view_host, port=args.view_port, max_points=args.view_points)
        except OptionalDependencyError as err:
            raise SystemExit(f"fvkv {command}: {err}") from None
        if viewer is not None:
            print(f"fvkv {command}: live view at {viewer.url}", flush=True)
        return cls(viewer, export, args.view_linger, cache, command)

    def on_result(self, result: dict, image=None) -> None:
        """Show one ``stream()`` result on the page (never waits on it)."""
        if self.viewer is not None:
            self.viewer.submit_result(result, image, self.cache)

    def finish(self, out: Path, points, colors, c2w, K, image_hw, frames=None) -> list[Path]:
        """Write the asked exports into ``out``, keep the page up ``linger`` seconds, close it.

        Parameters
        ----------
        out : Path
        points : array [N, 3], colors : uint8 [N, 3]
            The fused cloud written to ``points.ply``.
        c2w : [T, 4, 4], K : [T, 3, 3]
            Every frame's camera (``fvkv.eval.pose.pose_enc_to_c2w``).
        image_hw : (int, int)
        frames : sequence of int, optional
            Frame index of each camera (default ``0..T-1``).

        Returns
        -------
        list of Path
            Files written.
        """
        written = []
        try:
            if "glb" in self.export:
                from fvkv.view.export import export_glb
                from fvkv.view.state import TIER_NAMES
                from fvkv.view.updates import retained_frames

                held = retained_frames(self.cache) or {}
                roles = {f: TIER_NAMES[t] for f, t in held.items()}
                written.append(
                    export_glb(Path(out) / "points.glb", points, colors, c2w, K, image_hw, frames=frames, roles=roles)
                )
            if self.viewer is not None:
                self.viewer.flush()
                self._linger()
        finally:
            self.close()
        return written

    def _linger(self) -> None:
        if self.linger == 0:
            return
        print(
            f"fvkv {self.command}: the view stays up at {self.viewer.url}"
            + (" (Ctrl-C to quit)" if self.linger is None else f" for {self.linger:g} s"),
            flush=True,
        )
        try:
            end = None if self.linger is None else time.monotonic() + self.linger
            while end is None or time.monotonic() < end:
                time.sleep(0.2 if end is None else max(min(0.2, end - time.monotonic()), 0))
        except KeyboardInterrupt:
            pass

    def stats(self) -> dict | None:
        """The viewer's counts (``submitted``, ``dropped``, ``draws``, ...), None without ``--view``."""
        return None if self.viewer is None else self.viewer.stats()

    def close(self) -> None:
        if self.viewer is not None:
            self.viewer.close()

    def __enter__(self) -> StreamView:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

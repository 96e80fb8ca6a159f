"""A synthetic stream for the viewer, no model needed: ``python -m fvkv.view.demo [--port P] [--screenshot PNG]``.

A camera sweeps an arc in front of a small scene (a checkered floor, a coloured back wall, a ball); each
frame sees the scene points inside its frustum, rendered into a small image and depth map. A stand-in for
the bounded memory keeps frame 0 (first), up to two anchors (every tenth frame) and the newest mid-term
frames, so every tier appears on the page.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator

import numpy as np

from fvkv._spec import Tier
from fvkv.view.updates import FrameUpdate


def scene_points(n: int = 40_000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """World points [n, 3] and colours [n, 3] uint8 of the synthetic scene (OpenCV axes: y down, z forward)."""
    rng = np.random.default_rng(seed)
    k = n // 3
    floor = np.stack([rng.uniform(-3, 3, k), np.full(k, 1.0), rng.uniform(1, 6, k)], -1)
    checker = ((np.floor(floor[:, 0] * 2) + np.floor(floor[:, 2] * 2)) % 2)[:, None]
    floor_rgb = np.where(checker > 0, [[235, 235, 225]], [[70, 80, 95]])
    wall = np.stack([rng.uniform(-3, 3, k), rng.uniform(-2, 1, k), np.full(k, 6.0)], -1)
    t = (wall[:, 0] + 3) / 6
    wall_rgb = np.stack([40 + 200 * t, 120 + 60 * np.sin(3 * t), 230 - 190 * t], -1)
    m = n - 2 * k
    d = rng.normal(size=(m, 3))
    ball = d / np.linalg.norm(d, axis=1, keepdims=True) * 0.7 + [0.3, 0.3, 3.5]
    ball_rgb = np.tile([[230, 60, 50]], (m, 1)) * (0.6 + 0.4 * (-d[:, 1:2] / np.linalg.norm(d, axis=1)[:, None]))
    pts = np.concatenate([floor, wall, ball]).astype(np.float32)
    rgb = np.clip(np.concatenate([floor_rgb, wall_rgb, ball_rgb]), 0, 255).astype(np.uint8)
    return pts, rgb


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world [4, 4] at ``eye`` looking at ``target`` (OpenCV: z forward, y down)."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)  # world y is down, so x = down x forward points right
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([x, y, z], -1)
    c2w[:3, 3] = eye
    return c2w


def synthetic_updates(
    frames: int = 40,
    *,
    hw: tuple[int, int] = (96, 128),
    points_per_frame: int = 3000,
    mid: int = 4,
    color: tuple[int, int, int] | None = None,
    seed: int = 0,
) -> Iterator[FrameUpdate]:
    """Yield one :class:`FrameUpdate` per frame of the synthetic sweep.

    Parameters
    ----------
    frames : int
    hw : (int, int)
        Image size of the synthetic camera.
    points_per_frame : int
        Points each update carries at most.
    mid : int
        Mid-term frames the stand-in memory keeps (the newest).
    color : (r, g, b), optional
        Paint every point this colour (tests look for it on the page).
    seed : int
    """
    pts, rgb = scene_points(seed=seed)
    if color is not None:
        rgb = np.tile(np.asarray(color, np.uint8), (len(pts), 1))
    rng = np.random.default_rng(seed + 1)
    h, w = hw
    K = np.array([[0.9 * w, 0, w / 2], [0, 0.9 * w, h / 2], [0, 0, 1]])
    anchors: list[int] = []
    for i in range(frames):
        a = -0.8 + 1.6 * i / max(frames - 1, 1)
        c2w = _look_at(np.array([3.0 * np.sin(a), -0.5, 3.5 - 3.0 * np.cos(a)]), np.array([0.0, 0.2, 3.5]))
        cam = (pts - c2w[:3, 3]) @ c2w[:3, :3]
        z = cam[:, 2]
        front = z > 0.1
        uv = (cam[front] @ K.T)[:, :2] / z[front, None]
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        idx = np.flatnonzero(front)[inside]
        uv = uv[inside].astype(int)
        # A painter's render: far points first, so near ones overwrite them.
        order = np.argsort(-z[idx])
        image = np.full((h, w, 3), 250, np.uint8)
        depth = np.full((h, w), np.nan, np.float32)
        image[uv[order, 1], uv[order, 0]] = rgb[idx[order]]
        depth[uv[order, 1], uv[order, 0]] = z[idx[order]]
        pick = rng.choice(len(idx), size=min(points_per_frame, len(idx)), replace=False)
        if i and i % 10 == 0:
            anchors = (anchors + [i])[-2:]
        retained = {0: Tier.FIRST, **{f: Tier.ANCHOR for f in anchors}}
        retained.update({f: Tier.MID for f in range(max(1, i - mid + 1), i + 1) if f not in retained})
        yield FrameUpdate(
            frame=i,
            c2w=c2w,
            K=K,
            image_hw=(h, w),
            points=pts[idx[pick]],
            colors=rgb[idx[pick]],
            conf_rank=rng.random(len(pick)).astype(np.float32),
            image=image,
            depth=np.nan_to_num(depth, nan=float(np.nanmax(depth)) if np.isfinite(depth).any() else 0.0),
            retained=retained,
        )


def main(argv: list[str] | None = None) -> int:
    """Serve the synthetic stream; with ``--screenshot`` take one in headless Chromium and exit."""
    import time

    from fvkv.view.viewer import Viewer

    p = argparse.ArgumentParser(prog="python -m fvkv.view.demo", description=__doc__)
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--fps", type=float, default=10.0, help="frames per second of the synthetic stream")
    p.add_argument("--screenshot", default=None, help="write a PNG of the page (headless Chromium) and exit")
    args = p.parse_args(argv)
    if args.screenshot:
        from fvkv.view.browser import CHROMIUM_NAMES, find_chromium

        if find_chromium() is None:  # before the page and the stream, in one line
            print(
                f"{p.prog}: error: --screenshot needs Chromium: none of {', '.join(CHROMIUM_NAMES)} is on PATH "
                "(install one, e.g. apt-get install chromium, or set FVKV_CHROMIUM to its path)",
                file=sys.stderr,
            )
            return 2
    with Viewer(port=args.port, confidence=0.0) as viewer:
        print(f"live view at {viewer.url}", flush=True)
        for update in synthetic_updates(args.frames):
            viewer.submit(update)
            time.sleep(1.0 / args.fps)
        viewer.flush()
        if args.screenshot:
            from fvkv.view.browser import capture

            # Taken once the memory panel has rendered (it comes over the page's websocket after the canvas).
            shown = lambda dom: "memory holds" in dom or "does not report its frames" in dom  # noqa: E731
            try:
                dom = capture(viewer.url, args.screenshot, size=(1280, 760), timeout=90.0, until=shown)
            except (OSError, RuntimeError) as err:  # Chromium failed, or the PNG could not be written
                print(f"{p.prog}: error: {' '.join(str(err).split())[:300]}", file=sys.stderr)
                return 1
            if not shown(dom):
                print(f"the memory panel did not render within 90 s; {args.screenshot} lacks it", file=sys.stderr)
                return 1
            print(f"wrote {args.screenshot}")
            return 0
        print("stream done; Ctrl-C to quit", flush=True)
        try:
            while True:
                time.sleep(0.5)
        except KeyboardInterrupt:
            return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())

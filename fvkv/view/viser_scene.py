"""Drawing a :class:`fvkv.view.state.ViewState` in the browser with viser (the ``fvkv[view]`` extra).

The page: the fused cloud, the camera trajectory, one frustum per retained frame coloured by its tier
(first, anchors, mid-term), the current frame's in green with its image, evicted frames' faded and thinned;
a side panel with the current image and depth, the frames the memory holds, a confidence slider and a
pause button. Axes are the model's (OpenCV: y down), so the page's up is -y.
"""

from __future__ import annotations

import numpy as np

from fvkv._optional import optional_import
from fvkv.view.state import TIER_COLORS, ViewState, colorize

#: Most segments of the trajectory polyline (it is thinned evenly past that).
MAX_TRAJECTORY_SEGMENTS = 4096


def _wxyz(rot: np.ndarray) -> np.ndarray:
    """Rotation [3, 3] -> unit quaternion (w, x, y, z)."""
    from fvkv.eval.pose import rotmat_to_quat_xyzw

    x, y, z, w = rotmat_to_quat_xyzw(rot[None])[0]
    return np.array([w, x, y, z])


class ViserScene:
    """A viser server showing a :class:`ViewState`; what :class:`fvkv.view.Viewer` draws with by default.

    Parameters
    ----------
    host, port : str, int
        The page is served at ``http://host:port``.
    point_size : float, optional
        World size of a point (default: from the first frame's depth).
    frustum_image : bool
        Show the current frame's image inside its frustum.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8080,
        *,
        point_size: float | None = None,
        frustum_image: bool = True,
    ):
        viser = optional_import("viser", "view")
        if not 0 < int(port) < 65536:
            raise ValueError(f"port must be in 1..65535, got {port}")
        self.server = viser.ViserServer(host=host, port=int(port), verbose=False)
        self.host = host
        self.point_size = point_size
        self.frustum_image = frustum_image
        self.server.scene.set_up_direction("-y")
        self._frustums: dict[int, str] = {}
        self._framed = False
        gui = self.server.gui
        self.status = gui.add_markdown("waiting for the first frame")
        self.memory = gui.add_markdown("**memory**: no frame yet")
        self.slider = gui.add_slider("confidence", min=0.0, max=1.0, step=0.05, initial_value=0.5)
        self.pause = gui.add_button("Pause")
        blank = np.zeros((8, 8, 3), np.uint8)
        self.image = gui.add_image(blank, label="frame", format="jpeg")
        self.depth = gui.add_image(blank, label="depth", format="jpeg")

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host
        return f"http://{host}:{self.server.get_port()}"

    def bind(self, viewer) -> None:
        """Wire the slider and the pause button to ``viewer`` (:meth:`Viewer.set_confidence`, ``set_paused``)."""
        self.slider.value = viewer.confidence

        @self.slider.on_update
        def _(_event) -> None:
            viewer.set_confidence(float(self.slider.value))

        @self.pause.on_click
        def _(_event) -> None:
            viewer.set_paused(not viewer.paused)
            self.pause.label = "Resume" if viewer.paused else "Pause"

    def draw(self, state: ViewState, confidence: float, stats: dict) -> None:
        """Send what changed of ``state`` to the page (called on the viewer thread)."""
        latest = state.latest
        if latest is None:
            return
        scene = self.server.scene
        scale = state.scale or 0.1
        with self.server.atomic():
            pts, rgb = state.cloud.visible(confidence)
            scene.add_point_cloud(
                "/cloud",
                pts,
                rgb,
                point_size=self.point_size or (state.extent or 1.0) * 0.004,
                point_shape="rounded",
                point_shading="flat",  # the colours as given (the tests look for them)
                precision="float32",
            )
            self._draw_cameras(state, scale)
            self.memory.content = state.retained_markdown()
            self.status.content = (
                f"frame **{latest.frame}** · {len(pts)} of {len(state.cloud)} points shown · "
                f"{stats['dropped']} view updates dropped"
            )
            if latest.image is not None:
                self.image.image = latest.image
            if latest.depth is not None:
                self.depth.image = colorize(latest.depth)
        if not self._framed:
            self._frame_view(state)

    def _draw_cameras(self, state: ViewState, scale: float) -> None:
        scene = self.server.scene
        wanted = state.frustums()
        for frame in [f for f in self._frustums if f not in wanted]:
            scene.remove_by_name(f"/cameras/{frame}")
            del self._frustums[frame]
        for frame, role in wanted.items():
            if self._frustums.get(frame) == role:
                continue
            c2w, K, (h, w) = state.cameras[frame]
            current = role == "current" and self.frustum_image and state.latest.image is not None
            scene.add_camera_frustum(
                f"/cameras/{frame}",
                fov=float(2 * np.arctan(h / (2 * K[1, 1]))),
                aspect=w / h,
                scale=scale * (1.0 if role != "evicted" else 0.6),
                color=TIER_COLORS[role],
                thickness=scale * (0.04 if role != "evicted" else 0.015),
                image=state.latest.image if current else None,
                format="jpeg",
                wxyz=_wxyz(c2w[:3, :3]),
                position=c2w[:3, 3],
            )
            self._frustums[frame] = role
        centres = state.trajectory()
        if len(centres) >= 2:
            step = -(-(len(centres) - 1) // MAX_TRAJECTORY_SEGMENTS)
            path = np.concatenate([centres[::step], centres[-1:]]) if (len(centres) - 1) % step else centres[::step]
            segments = np.stack([path[:-1], path[1:]], axis=1).astype(np.float32)
            scene.add_line_segments("/trajectory", segments, colors=(90, 90, 90), thickness=scale * 0.02)

    def _frame_view(self, state: ViewState) -> None:
        """Point the page's camera at the first frame's points, from behind and above its camera."""
        if state.extent is None:
            return
        first = next(iter(state.cameras.values()))[0]
        target = np.median(state.latest.points, axis=0) if len(state.latest.points) else first[:3, 3]
        d = state.extent
        eye = target + first[:3, :3] @ np.array([0.0, -0.6 * d, -1.5 * d])
        up = -first[:3, 1]
        cam = self.server.initial_camera
        cam.position, cam.look_at, cam.up = tuple(eye), tuple(target), tuple(up)
        for client in self.server.get_clients().values():
            client.camera.position, client.camera.look_at, client.camera.up_direction = (
                tuple(eye),
                tuple(target),
                tuple(up),
            )
        self._framed = True

    def close(self) -> None:
        self.server.stop()

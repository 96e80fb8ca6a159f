"""Frame sources for streaming: tensors, image files, a folder of images or a video, sized as StreamVGGT expects.

StreamVGGT takes RGB in [0, 1], 518 pixels wide with the height rounded to a multiple of 14 (its ``crop``
preprocessing: bicubic resize to width 518, centre-crop the height to 518 if it is taller).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from pathlib import Path

import torch
import torch.nn.functional as F

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v")
TARGET_WIDTH = 518
PATCH = 14


def _resized_height(height: int, width: int) -> int:
    """Height after resizing to width 518 (aspect kept), rounded to a multiple of 14."""
    return round(height * (TARGET_WIDTH / width) / PATCH) * PATCH


def _crop_height(image: torch.Tensor) -> torch.Tensor:
    """[3, H, W] -> centre crop of the height to 518 when taller (StreamVGGT's crop mode)."""
    if image.shape[1] <= TARGET_WIDTH:
        return image
    top = (image.shape[1] - TARGET_WIDTH) // 2
    return image[:, top : top + TARGET_WIDTH]


def _resize_tensor(image: torch.Tensor) -> torch.Tensor:
    """[3, H, W] in [0, 1] -> StreamVGGT size (bicubic, antialiased; centre crop when taller than 518)."""
    _, h, w = image.shape
    out = F.interpolate(
        image[None].float(),
        size=(_resized_height(h, w), TARGET_WIDTH),
        mode="bicubic",
        align_corners=False,
        antialias=True,
    )[0].clamp(0, 1)
    return _crop_height(out)


def prepare_tensor(image: torch.Tensor) -> torch.Tensor:
    """A frame tensor [3, H, W] (or [1, 3, H, W]) in [0, 1]; resized only if H or W is not a multiple of 14."""
    if not isinstance(image, torch.Tensor):
        raise TypeError(f"frame must be a tensor, a path or a folder, got {type(image).__name__}")
    if image.dim() == 4 and image.shape[0] == 1:
        image = image[0]
    if image.dim() != 3 or image.shape[0] != 3:
        raise ValueError(f"frame tensors must have shape [3, H, W], got {list(image.shape)}")
    if image.shape[1] % PATCH or image.shape[2] % PATCH:
        image = _resize_tensor(image)
    return image


def load_image(path: Path) -> torch.Tensor:
    """An image file as [3, H, W] in [0, 1] at StreamVGGT's size (PIL bicubic, like its loader)."""
    from PIL import Image

    if not path.is_file():
        raise FileNotFoundError(f"image not found: {path}")
    with Image.open(path) as img:
        img = img.convert("RGB")
        w, h = img.size
        new_h = _resized_height(h, w)
        img = img.resize((TARGET_WIDTH, new_h), Image.Resampling.BICUBIC)
        data = torch.frombuffer(bytearray(img.tobytes()), dtype=torch.uint8).view(new_h, TARGET_WIDTH, 3)
    return _crop_height(data.permute(2, 0, 1).float() / 255.0)


def _video_frames(path: Path, stride: int) -> Iterator[torch.Tensor]:
    try:
        import cv2
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("reading a video needs opencv: pip install 'fvkv[eval]'") from err
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise FileNotFoundError(f"could not open video: {path}")
    index = 0
    try:
        while True:
            ok, bgr = capture.read()
            if not ok:
                break
            if index % stride == 0:
                rgb = torch.from_numpy(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)).permute(2, 0, 1).float() / 255.0
                yield _resize_tensor(rgb)
            index += 1
    finally:
        capture.release()


def iter_frames(source, *, stride: int = 1, max_frames: int | None = None) -> Iterator[torch.Tensor]:
    """Frames [3, H, W] in [0, 1] from tensors, image paths, a folder of images or a video file.

    Parameters
    ----------
    source : Tensor[T, 3, H, W] | iterable of Tensor[3, H, W] or paths | str/Path to a folder or video
    stride : int
        Keep every ``stride``-th frame.
    max_frames : int, optional
        Stop after this many frames (applied after the stride).
    """
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    frames: Iterable
    if isinstance(source, (str, Path)):
        path = Path(source)
        if path.is_dir():
            files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not files:
                raise FileNotFoundError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in folder {path}")
            frames = (load_image(p) for p in files[::stride])
        elif path.suffix.lower() in VIDEO_SUFFIXES:
            frames = _video_frames(path, stride)
        elif path.suffix.lower() in IMAGE_SUFFIXES:
            frames = [load_image(path)]
        else:
            raise FileNotFoundError(f"frames source is neither a folder, an image nor a video: {path}")
    elif isinstance(source, torch.Tensor) and source.dim() == 4:
        frames = (prepare_tensor(f) for f in source[::stride])
    else:
        frames = (
            load_image(Path(f)) if isinstance(f, (str, Path)) else prepare_tensor(f)
            for i, f in enumerate(source)
            if i % stride == 0
        )
    for count, frame in enumerate(frames):
        if max_frames is not None and count >= max_frames:
            return
        yield frame


def count_frames(source, *, stride: int = 1, max_frames: int | None = None) -> int | None:
    """How many frames :func:`iter_frames` yields for ``source``, when that is known without reading it.

    Known for a frame tensor, a sized iterable (list, tuple), a folder of images and one image file;
    unknown (None) for a video and for an unsized iterable, unless ``max_frames`` bounds it (then
    ``max_frames`` is returned: at most that many frames come).

    Parameters
    ----------
    source, stride, max_frames
        As for :func:`iter_frames`.

    Returns
    -------
    int or None
    """
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    total: int | None = None
    if isinstance(source, (str, Path)):
        path = Path(source)
        if path.is_dir():
            total = sum(1 for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        elif path.suffix.lower() in IMAGE_SUFFIXES:
            total = 1
            stride = 1  # one image is one frame whatever the stride
    elif isinstance(source, torch.Tensor) and source.dim() == 4:
        total = source.shape[0]
    elif hasattr(source, "__len__") and not isinstance(source, torch.Tensor):
        total = len(source)
    if total is None:
        return max_frames
    count = math.ceil(total / stride)
    return count if max_frames is None else min(count, max_frames)

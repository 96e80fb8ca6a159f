"""Frame sources for streaming: tensors, images, a folder, a video, a camera or a stream URL, sized for StreamVGGT.

StreamVGGT takes RGB in [0, 1], 518 pixels wide with the height rounded to a multiple of 14 (its ``crop``
preprocessing: bicubic resize to width 518, centre-crop the height to 518 if it is taller).

Videos, cameras (an index such as ``0``) and stream URLs (``rtsp://``, ``http://``, ...) are decoded one
frame at a time, as the stream asks for them, through OpenCV (or PyAV when OpenCV is not installed; PyAV
opens files and URLs, not camera indices): a video is never held in memory whole.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Iterator
from pathlib import Path

import torch
import torch.nn.functional as F

from fvkv._validate import integer

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v")
TARGET_WIDTH = 518
PATCH = 14
#: ``scheme://...``: a stream URL (OpenCV/FFmpeg open rtsp, rtmp, http(s), udp, tcp, srt, ...).
_URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")
# What pathlib leaves of a URL: it folds "//" into "/" ("rtsp://host/x" -> "rtsp:/host/x").
_FOLDED_URL = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*):/(?!/)")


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


#: What a frame tensor may hold: RGB in [0, 1] as floats (a uint8 image is refused, not divided; float64 is read
#: as float32, the models' own dtype).
FRAME_DTYPES = (torch.float32, torch.float16, torch.bfloat16, torch.float64)
#: Values a frame may reach: [0, 1] and the overshoot of a bicubic resize. Past them the frame is in another
#: convention (0-255, or normalised by a mean and std), which the models would read without an error.
FRAME_RANGE = (-0.5, 1.5)


def prepare_tensor(image: torch.Tensor, index: int | None = None) -> torch.Tensor:
    """A frame tensor [3, H, W] (or [1, 3, H, W]) in [0, 1]; resized only if H or W is not a multiple of 14.

    Its dtype must be one of :data:`FRAME_DTYPES` (float64 becomes float32). On the CPU its values are checked
    to lie in :data:`FRAME_RANGE` (NaN fails), on a GPU not (that would wait for the device at every frame).
    ``index`` names the frame in errors.
    """
    name = "frame" if index is None else f"frames[{index}]"
    if not isinstance(image, torch.Tensor):
        raise TypeError(f"{name} must be a tensor, a path or a folder, got {type(image).__name__}")
    if image.dim() == 4 and image.shape[0] == 1:
        image = image[0]
    if image.dim() != 3 or image.shape[0] != 3:
        raise ValueError(f"{name} must have shape [3, H, W], got {list(image.shape)}")
    if image.dtype not in FRAME_DTYPES:
        raise TypeError(
            f"{name} must be RGB in [0, 1] as floats (float32, float16, bfloat16), got {image.dtype}"
            + (" (divide a uint8 image by 255)" if image.dtype == torch.uint8 else "")
        )
    if image.dtype == torch.float64:
        image = image.float()
    if image.device.type == "cpu" and image.numel():
        finite = torch.isfinite(image)
        if not bool(finite.all()):
            # Say what is wrong: aminmax of a NaN frame reads "values in [nan, nan]", which names no value.
            nans = int(torch.isnan(image).sum())
            what = "NaN" if nans else "inf"
            bad = nans if nans else int((~finite).sum())
            raise ValueError(f"{name} must be RGB in [0, 1] but holds {what} ({bad} of {image.numel()} values)")
        low, high = (float(x) for x in torch.aminmax(image.float()))
        if not (FRAME_RANGE[0] <= low and high <= FRAME_RANGE[1]):  # NaN compares False
            hint = " (0-255 values? divide by 255)" if high > 2 else ""
            raise ValueError(f"{name} must be RGB in [0, 1], got values in [{low:g}, {high:g}]{hint}")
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


def live_source(source) -> int | str | None:
    """The camera index or stream URL ``source`` names, or None if it names a file, a folder or nothing live.

    A camera is an int, or a string of digits that is not an existing path (``"0"``); a stream URL is a
    string (or a Path, which folds the ``//``) of the form ``scheme://...``.
    """
    if isinstance(source, bool):
        return None
    if isinstance(source, int):
        if source < 0:
            raise ValueError(f"a camera index must be >= 0, got {source}")
        return source
    if not isinstance(source, (str, Path)) or Path(source).exists():
        return None
    text = str(source)
    if text.isdigit():
        return int(text)
    if _URL.match(text):
        return text
    if isinstance(source, Path) and _FOLDED_URL.match(text):
        return _FOLDED_URL.sub(r"\1://", text, count=1)
    return None


def parse_source(text: str) -> int | str | Path:
    """A command line's INPUT: a camera index (int), a stream URL (str) or a Path (an argparse ``type``)."""
    live = live_source(text)
    return Path(text) if live is None else live


def _cv2_frames(source, stride: int, live: bool) -> Iterator[torch.Tensor]:
    import cv2

    capture = cv2.VideoCapture(source)
    if not capture.isOpened():
        what = f"camera {source}" if isinstance(source, int) else ("stream" if live else "video")
        raise FileNotFoundError(f"could not open {what}: {source}")
    if live:
        # A live source runs at its own rate: hold one frame, so each read is the newest, not a stale backlog.
        capture.set(cv2.CAP_PROP_BUFFERSIZE, 1)
    index = 0
    try:
        while True:
            if index % stride:
                # Skipped frames are grabbed (demuxed) but not decoded into an image.
                if not capture.grab():
                    break
                index += 1
                continue
            ok, bgr = capture.read()
            if not ok:
                break
            rgb = torch.from_numpy(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)).permute(2, 0, 1).float() / 255.0
            yield _resize_tensor(rgb)
            index += 1
    finally:
        capture.release()


def _av_frames(source, stride: int) -> Iterator[torch.Tensor]:
    import av

    if isinstance(source, int):
        raise ImportError(f"reading camera {source} needs opencv: pip install opencv-python-headless")
    try:
        container = av.open(str(source))
    except av.error.FFmpegError as err:
        raise FileNotFoundError(f"could not open video: {source} ({err})") from None
    try:
        for index, frame in enumerate(container.decode(video=0)):
            if index % stride == 0:
                rgb = torch.from_numpy(frame.to_ndarray(format="rgb24")).permute(2, 0, 1).float() / 255.0
                yield _resize_tensor(rgb)
    finally:
        container.close()


def _video_frames(path, stride: int, live: bool = False) -> Iterator[torch.Tensor]:
    """Frames of a video file, camera index or stream URL, decoded lazily (OpenCV, else PyAV)."""
    import importlib.util

    source = path if isinstance(path, int) or live else str(path)
    if importlib.util.find_spec("cv2") is not None:
        return _cv2_frames(source, stride, live)
    if importlib.util.find_spec("av") is not None:
        return _av_frames(source, stride)
    raise ImportError(
        "reading a video, camera or stream needs opencv (pip install 'fvkv[eval]') or PyAV (pip install av)"
    )


def iter_frames(
    source, *, stride: int = 1, max_frames: int | None = None, empty_ok: bool = False, start: int = 0
) -> Iterator[torch.Tensor]:
    """Frames [3, H, W] in [0, 1] from tensors, image paths, a folder of images or a video file.

    Parameters
    ----------
    source : Tensor[T, 3, H, W] | iterable of Tensor[3, H, W] or paths | str/Path to a folder or video |
        camera index (int or ``"0"``) | stream URL (``"rtsp://..."``)
        Videos, cameras and streams are decoded lazily; a camera or stream ends when a read fails.
    stride : int
        Keep every ``stride``-th frame.
    max_frames : int, optional
        Stop after this many frames (applied after the stride).
    empty_ok : bool
        A source with no frame ends quietly (one of many, as in ``stream_many``); by default it raises
        ``ValueError``, after the last read (an empty tensor or list, a used-up iterator, an unreadable video).
    start : int
        Skip the first ``start`` frames (counted after the stride; ``max_frames`` still counts them): where a
        resumed stream goes on. Skipped images and tensors are not read or prepared (a video's frames are decoded
        and dropped). A source that ends before frame ``start``, or a ``max_frames`` below it, raises
        ``ValueError``; one that ends exactly there yields nothing.
    """
    _check_read_options(stride, max_frames)
    start = integer("start (frames to skip)", start, minimum=0)
    if max_frames is not None and start > max_frames:
        raise ValueError(f"start ({start}) is past max_frames ({max_frames}): there is no frame {start} to go on at")
    skipped = start
    frames: Iterable
    live = live_source(source)
    if live is not None:
        frames = _video_frames(live, stride, live=True)
    elif isinstance(source, (str, Path)):
        path = Path(source)
        if path.is_dir():
            files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not files:
                raise FileNotFoundError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in folder {path}")
            frames = (load_image(p) for p in _skipped(files[::stride], start, source))
            start = 0
        elif path.suffix.lower() in VIDEO_SUFFIXES:
            frames = _video_frames(path, stride)
        elif path.suffix.lower() in IMAGE_SUFFIXES:
            frames = (load_image(p) for p in _skipped([path], start, source))
            start = 0
        else:
            raise FileNotFoundError(f"frames source is neither a folder, an image nor a video: {path}")
    elif isinstance(source, torch.Tensor) and source.dim() == 4:
        kept = _skipped(source[::stride], start, source)
        frames = (prepare_tensor(f, (i + start) * stride) for i, f in enumerate(kept))
        start = 0
    elif isinstance(source, torch.Tensor) or not isinstance(source, Iterable):
        raise TypeError(
            "frames must be a [T, 3, H, W] tensor, an iterable of [3, H, W] tensors or paths, a folder, a video, "
            f"a camera index or a stream URL, got {_describe(source)}"
        )
    else:
        # Skipped entries are counted, not read: a path is not opened, a tensor not prepared.
        frames = (
            load_image(Path(f)) if isinstance(f, (str, Path)) else prepare_tensor(f, i)
            for i, f in _skipped_lazily(((i, f) for i, f in enumerate(source) if i % stride == 0), start, source)
        )
        start = 0
    if start:  # a video or a camera: decoded, then dropped
        frames = _skipped_lazily(frames, start, source)
    count = skipped
    if max_frames is not None and count >= max_frames:
        return
    for frame in frames:
        count += 1
        yield frame
        if max_frames is not None and count >= max_frames:
            return  # before reading the next frame: past the cap nothing is read (a bad file there is no error)
    if count == 0 and not empty_ok:
        raise ValueError(f"frames holds no frame: {_describe(source)}")


def _skipped(frames, start: int, source) -> list:
    """``frames`` (a sequence) without its first ``start``; ``ValueError`` when it holds fewer than ``start``."""
    if len(frames) < start:
        raise ValueError(f"frames holds {len(frames)} frames, fewer than the {start} to skip: {_describe(source)}")
    return frames[start:]


def _skipped_lazily(frames, start: int, source) -> Iterator:
    """``frames`` (an iterator) without its first ``start``; ``ValueError`` when it ends before them."""
    for seen in range(start):
        if next(frames, _END) is _END:
            raise ValueError(f"frames ended after {seen} frames, before the {start} to skip: {_describe(source)}")
    yield from frames


_END = object()


def _check_read_options(stride, max_frames) -> None:
    """``stride`` an int >= 1 and ``max_frames`` None or an int >= 1 (numpy integers too), else an error naming
    the argument."""
    integer("stride", stride, minimum=1)
    integer("max_frames", max_frames, minimum=1, allow_none=True)


def _describe(source) -> str:
    """A short name of a frames source for messages (a tensor by its shape, not its values)."""
    if isinstance(source, torch.Tensor):
        return f"a tensor of shape {list(source.shape)}"
    return repr(source) if isinstance(source, (str, Path, int)) else f"a {type(source).__name__}"


def count_frames(source, *, stride: int = 1, max_frames: int | None = None) -> int | None:
    """How many frames :func:`iter_frames` yields for ``source``, when that is known without reading it.

    Known for a frame tensor, a sized iterable (list, tuple), a folder of images and one image file;
    unknown (None) for a video, a camera, a stream URL and an unsized iterable, unless ``max_frames`` bounds it (then
    ``max_frames`` is returned: at most that many frames come).

    Parameters
    ----------
    source, stride, max_frames
        As for :func:`iter_frames`.

    Returns
    -------
    int or None
    """
    _check_read_options(stride, max_frames)
    total: int | None = None
    if live_source(source) is not None:
        pass
    elif isinstance(source, (str, Path)):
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

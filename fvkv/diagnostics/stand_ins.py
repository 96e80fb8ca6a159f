"""Stand-ins for a checkpoint and a video: StreamVGGT with random weights and a synthetic camera sweep.

For runs and tests that must not need StreamVGGT's weights or a dataset (``fvkv drift --random-weights``, the
benchmarks, the CPU tests at the tiny size): they exercise the machinery, not the model's quality.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from fvkv._validate import integer


def random_streamvggt(size: str = "full", *, device: torch.device | str = "cpu", seed: int = 0):
    """A StreamVGGT with random weights, built from the installed ``streamvggt`` package's own classes.

    Aggregator, camera head, depth head and point head (what :func:`stream` runs); not the track head.

    Parameters
    ----------
    size : ``"full"`` or ``"tiny"``
        ``"full"``: StreamVGGT's architecture (ViT-L patch embed, 24 + 24 blocks of width 1024, 16 heads) for
        518-wide frames. ``"tiny"``: a conv patch embed and 2 + 2 blocks of width 64 with 4 heads, small heads
        (for tests on the CPU; frames 56 x 70, see :func:`synthetic_video`).
    device : torch.device or str
        Where the weights are made (made there directly: the full model's initialisation is slow on a CPU).
    seed : int

    Raises
    ------
    ImportError
        When StreamVGGT is not importable (fvkv does not ship it).
    """
    if size not in ("full", "tiny"):
        raise ValueError(f"size must be 'full' or 'tiny', got {size!r}")
    from fvkv.integrations.streamvggt.streaming import STREAMVGGT_MISSING

    try:
        from streamvggt.heads.camera_head import CameraHead
        from streamvggt.heads.dpt_head import DPTHead
        from streamvggt.models.aggregator import Aggregator
    except ImportError as err:
        raise ImportError(STREAMVGGT_MISSING) from err
    torch.manual_seed(seed)
    model = torch.nn.Module()
    with torch.device(device):
        if size == "full":
            model.aggregator = Aggregator()
            model.camera_head = CameraHead(dim_in=2048)
            model.depth_head = DPTHead(dim_in=2048, output_dim=2, activation="exp", conf_activation="expp1")
            model.point_head = DPTHead(dim_in=2048, output_dim=4, activation="inv_log", conf_activation="expp1")
        else:
            model.aggregator = Aggregator(
                img_size=56, patch_size=14, embed_dim=64, depth=2, num_heads=4, patch_embed="conv"
            )
            model.camera_head = CameraHead(dim_in=128, trunk_depth=2, num_heads=4)
            dpt = dict(
                dim_in=128,
                features=16,
                out_channels=[8, 16, 32, 32],
                intermediate_layer_idx=[0, 1, 1, 1],
                conf_activation="expp1",
            )
            model.depth_head = DPTHead(output_dim=2, activation="exp", **dpt)
            model.point_head = DPTHead(output_dim=4, activation="inv_log", **dpt)
    return model.eval()


#: Frame size (height, width) of :func:`synthetic_video` per :func:`random_streamvggt` size.
VIDEO_SIZES = {"full": (392, 518), "tiny": (56, 70)}


def synthetic_video(frames: int, height: int = 392, width: int = 518, *, seed: int = 0) -> torch.Tensor:
    """A camera panning over a random smooth texture and back: frames ``[T, 3, height, width]`` in [0, 1].

    The view moves right for the first half of the stream and returns for the second half, so the last
    frames revisit the first ones' place: the structure a frame memory has to cover. For runs with random
    weights, where no video is given.
    """
    frames = integer("frames", frames, minimum=1)
    gen = torch.Generator().manual_seed(seed)
    canvas_w = 2 * width
    # Noise at three scales, upsampled: smooth structure with some detail, as a scene has.
    texture = torch.zeros(1, 3, height, canvas_w)
    for cells in (4, 12, 40):
        coarse = torch.rand(1, 3, cells, max(2, cells * canvas_w // height), generator=gen)
        texture += F.interpolate(coarse, size=(height, canvas_w), mode="bicubic", align_corners=False) / 3
    texture = texture.clamp(0, 1)
    out = torch.empty(frames, 3, height, width)
    for t in range(frames):
        phase = t / max(frames - 1, 1)
        offset = round((width - 1) * (1 - math.cos(2 * math.pi * phase)) / 2)  # 0 -> width - 1 -> 0
        out[t] = texture[0, :, :, offset : offset + width]
    return out


def fit_frame(frame: torch.Tensor, size: str) -> torch.Tensor:
    """A frame ``[3, H, W]`` at the width :func:`random_streamvggt` of ``size`` is made for (:data:`VIDEO_SIZES`).

    ``"full"``: unchanged (fvkv's frame readers already give 518-wide frames). ``"tiny"``: resized to 70 pixels
    wide, the aspect kept, the height rounded to a multiple of 14 (at least 14), so that a CPU run of the tiny
    model on a real folder or video takes a fraction of a second per frame.
    """
    if size not in VIDEO_SIZES:
        raise ValueError(f"size must be one of {sorted(VIDEO_SIZES)}, got {size!r}")
    width = VIDEO_SIZES[size][1]
    if size == "full" or frame.shape[-1] == width:
        return frame
    height = max(14, round(frame.shape[-2] * width / frame.shape[-1] / 14) * 14)
    resized = F.interpolate(frame[None].float(), size=(height, width), mode="bilinear", antialias=True)
    return resized[0].clamp(0, 1)

"""Synthetic frame streams for the cache tests (keys with a per-frame direction, values that name the frame)."""

from __future__ import annotations

import numpy as np
import torch

from fvkv import FrameKVConfig, FrameStats


def frame_keys(
    rng: np.random.Generator, layers: int, batch: int, heads: int, tokens: int, dim: int, *, dtype=torch.float32
) -> list[torch.Tensor]:
    """Keys [B, H, N, D] per layer: a random direction per frame, layer and stream, plus noise."""
    out = []
    for _ in range(layers):
        mean = rng.normal(size=(batch, 1, 1, dim))
        noise = 0.3 * rng.normal(size=(batch, heads, tokens, dim))
        out.append(torch.from_numpy(mean + noise).to(dtype))
    return out


def frame_values(
    t: int, layers: int, batch: int, heads: int, tokens: int, dim: int, *, dtype=torch.float32
) -> list[torch.Tensor]:
    """Values whose every entry encodes (frame, layer, stream) exactly, so returned K/V can be audited."""
    out = []
    for l in range(layers):
        code = torch.tensor([t + 1000 * l + 100000 * b for b in range(batch)], dtype=torch.float64)
        out.append(code.view(batch, 1, 1, 1).expand(batch, heads, tokens, dim).to(dtype).clone())
    return out


def decode_frame(value: float, layer: int, stream: int) -> int:
    return int(round(value)) - 1000 * layer - 100000 * stream


def random_stats(rng: np.random.Generator, batch: int, *, size: int = 8) -> FrameStats:
    """Statistics with varied confidence, sharpness and pose so the anchor tier has choices to make."""
    conf = torch.from_numpy(rng.uniform(0.5, 3.0, size=(batch, size, size))).float()
    blur = rng.uniform(0.0, 1.0, size=(batch, 1, 1, 1))
    image = torch.from_numpy(rng.uniform(0, 1, size=(batch, 3, size, size)) * (0.2 + blur)).float()
    pose = torch.from_numpy(rng.normal(size=(batch, 9))).float()
    return FrameStats(confidence=conf, image=image, pose_enc=pose)


def write_image_folder(path, count: int, size: tuple[int, int] = (30, 40), seed: int = 0):
    """Write ``count`` random RGB pngs ``00.png, 01.png, ...`` of ``size`` (H, W) into a new folder ``path``."""
    from PIL import Image

    rng = np.random.default_rng(seed)
    path.mkdir()
    for i in range(count):
        Image.fromarray(rng.uniform(0, 255, size=(*size, 3)).astype(np.uint8)).save(path / f"{i:02d}.png")
    return path


#: The small cache shapes of the state and numerics tests: layers, heads, tokens per frame, head dim.
SMALL_SHAPES = (2, 2, 3, 8)


def small_config(**opts) -> FrameKVConfig:
    """A FrameKVConfig of :data:`SMALL_SHAPES`, M = 3, two lanes, fp32 on the torch path; ``opts`` override."""
    L, H, N, D = SMALL_SHAPES
    base = dict(
        num_layers=L, num_heads=H, head_dim=D, tokens_per_frame=N, mid_capacity=3, batch_size=2,
        dtype=torch.float32, backend="torch",
    )  # fmt: skip
    return FrameKVConfig(**{**base, **opts})

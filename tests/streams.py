"""Synthetic frame streams for the cache tests (keys with a per-frame direction, values that name the frame)."""

from __future__ import annotations

import numpy as np
import torch

from fvkv import FrameKVConfig, FrameStats
from fvkv._spec import protected_newest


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


def _frames_in(values: torch.Tensor, mask: torch.Tensor | None, layer: int, stream: int) -> dict[int, int]:
    """frame -> number of attended tokens of head 0, read from the returned values."""
    vals = values[stream, 0, :, 0]
    if mask is not None:
        vals = vals[mask[stream, 0, 0]]
    frames, counts = np.unique([decode_frame(v, layer, stream) for v in vals.tolist()], return_counts=True)
    return dict(zip(frames.tolist(), counts.tolist()))


def check_retention_invariants(cache, frames: int = 80, seed: int = 0) -> None:
    """Stream ``frames`` random frames through a FrameKVCache and check, at every frame, what every policy keeps.

    Each retained frame is attended exactly once (all N tokens), plus the new frame, through a static zero-copy
    view of one pool; after ``end_frame`` the tiers stay within their capacities, the first frame (when kept) and
    the ``max(recent, 1)`` newest mid-term candidates (the new frame among them) stay; no frame is held twice, and the
    pool neither grows nor moves.
    """
    cfg = cache.cfg
    L, B, H, N, D, P = cfg.num_layers, cfg.batch_size, cfg.num_heads, cfg.tokens_per_frame, cfg.head_dim, cfg.num_slots
    rng = np.random.default_rng(seed)
    nbytes = cache.nbytes()
    pointers = {id(t): t.data_ptr() for t in cache._state_tensors().values()}
    views = None
    previous = [[[] for _ in range(B)] for _ in range(L)]
    mids = [[[] for _ in range(B)] for _ in range(L)]  # last frame's mid-term bank
    for t in range(frames):
        keys = frame_keys(rng, L, B, H, N, D)
        values = frame_values(t, L, B, H, N, D)
        returned = []
        for l in range(L):
            k_all, v_all = cache.update(keys[l], values[l], l)
            assert k_all.shape == v_all.shape == (B, H, P * N, D)  # static from the first frame
            returned.append((k_all, v_all))
            mask = cache.attn_mask()
            for b in range(B):
                seen = _frames_in(v_all, mask, l, b)
                assert seen == {f: N for f in previous[l][b] + [t]}, f"frame {t} layer {l} stream {b}"
        if views is None:
            views = [(k.data_ptr(), v.data_ptr()) for k, v in returned]
        assert [(k.data_ptr(), v.data_ptr()) for k, v in returned] == views  # zero-copy views of one pool
        cache.end_frame(random_stats(rng, B))
        for l in range(L):
            ids = cache.frame_ids(l)
            tiers = cache.tiers(l)
            for b in range(B):
                kept = [f for f in ids[b].tolist() if f >= 0]
                anchors = tiers["anchors"][b].tolist()
                mid = tiers["mid"][b].tolist()
                assert len(kept) <= cfg.budget_frames
                assert len(mid) <= cfg.mid_capacity
                assert len(anchors) <= cfg.num_anchors
                if cfg.keep_first:
                    assert tiers["first"][b].tolist() == [0]
                assert len(set(kept)) == len(kept)
                assert t in kept, f"frame {t} (the newest) was evicted at layer {l} stream {b}"
                if t not in anchors and not (cfg.keep_first and t == 0):  # t was a mid-term candidate
                    candidates = sorted(set(mids[l][b]) | {t})  # the recent reserve stays with the new frame
                    reserve = candidates[-protected_newest(cfg.recent) :]
                    assert set(reserve) <= set(mid), f"frame {t} layer {l} stream {b}: {reserve} not all in {mid}"
                previous[l][b] = kept
                mids[l][b] = mid
        assert cache.nbytes() == nbytes
        assert {id(t): t.data_ptr() for t in cache._state_tensors().values()} == pointers

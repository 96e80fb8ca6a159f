"""A small model that follows StreamVGGT's cache protocol exactly, written for fvkv's tests.

It is written from the protocol described in ``docs/streamvggt.md`` (it contains none of StreamVGGT's
code): the attention of a cached block concatenates RAW keys and values as ``[B, H, F, N, D]`` on dim 2,
flattens them, then applies ``k_norm`` and 2-D RoPE (positions repeated per frame) to the whole cache;
the aggregator alternates frame and global blocks and derives the frame count from
``past_key_values[0][0].shape[2]`` to pick the first-frame or the other camera/register tokens; the camera
head's trunk blocks append one entry per refinement iteration. Attribute names mirror StreamVGGT's, since
they are the layout the adapter patches.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class PositionGetter:
    """(y, x) grid positions of the patches, [B, h*w, 2] long."""

    def __call__(self, batch: int, h: int, w: int, device) -> torch.Tensor:
        ys, xs = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
        grid = torch.stack([ys.reshape(-1), xs.reshape(-1)], dim=-1)
        return grid[None].expand(batch, -1, -1).clone()


class Rope2D(nn.Module):
    """2-D rotary embedding: first half of the head dim rotates with y, the second with x."""

    def __init__(self, frequency: float = 100.0):
        super().__init__()
        self.frequency = frequency

    def _compute_frequency_components(self, dim: int, seq_len: int, device, dtype):
        inv = 1.0 / self.frequency ** (torch.arange(0, dim, 2, device=device).float() / dim)
        angles = torch.outer(torch.arange(seq_len, device=device, dtype=torch.float32), inv)
        angles = torch.cat([angles, angles], dim=-1).to(dtype)
        return angles.cos(), angles.sin()

    def _apply_1d_rope(self, x, positions, cos_table, sin_table):
        cos = F.embedding(positions, cos_table)[:, None]
        sin = F.embedding(positions, sin_table)[:, None]
        half = x.shape[-1] // 2
        rotated = torch.cat([-x[..., half:], x[..., :half]], dim=-1)
        return x * cos + rotated * sin

    def forward(self, tokens: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        dim = tokens.shape[-1] // 2
        cos_table, sin_table = self._compute_frequency_components(
            dim, int(positions.max()) + 1, tokens.device, tokens.dtype
        )
        y_part, x_part = tokens.chunk(2, dim=-1)
        return torch.cat(
            [
                self._apply_1d_rope(y_part, positions[..., 0], cos_table, sin_table),
                self._apply_1d_rope(x_part, positions[..., 1], cos_table, sin_table),
            ],
            dim=-1,
        )


class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int, qk_norm: bool = False, rope=None):
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.q_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim)
        self.rope = rope

    def forward(self, x, pos=None, attn_mask=None, past_key_values=None, use_cache=False):
        B, N, C = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        pos_k = pos
        if use_cache:
            k, v = k[:, :, None], v[:, :, None]
            if past_key_values is not None:
                k = torch.cat([past_key_values[0], k], dim=2)
                v = torch.cat([past_key_values[1], v], dim=2)
            new_kv = (k, v)
            frames = k.shape[2]
            k = k.flatten(2, 3)
            v = v.flatten(2, 3)
            if pos is not None:
                pos_k = pos.repeat(1, frames, 1)
        q, k = self.q_norm(q), self.k_norm(k)
        if self.rope is not None:
            q, k = self.rope(q, pos), self.rope(k, pos_k)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)
        out = self.proj(out.transpose(1, 2).reshape(B, N, C))
        return (out, new_kv) if use_cache else out


class Block(nn.Module):
    def __init__(self, dim: int, num_heads: int, qk_norm: bool = False, rope=None):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, num_heads, qk_norm=qk_norm, rope=rope)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))
        # Layer scales as StreamVGGT's (init_values=0.01), not the identity, so that their order is tested.
        self.ls1 = LayerScale(dim)
        self.ls2 = LayerScale(dim)

    def forward(self, x, pos=None, attn_mask=None, past_key_values=None, use_cache=False):
        if use_cache:
            out, new_kv = self.attn(self.norm1(x), pos=pos, past_key_values=past_key_values, use_cache=True)
            x = x + self.ls1(out)
            return x + self.ls2(self.mlp(self.norm2(x))), new_kv
        x = x + self.ls1(self.attn(self.norm1(x), pos=pos, attn_mask=attn_mask))
        return x + self.ls2(self.mlp(self.norm2(x)))


class LayerScale(nn.Module):
    def __init__(self, dim: int, init: float = 0.5):
        super().__init__()
        self.gamma = nn.Parameter(init * torch.ones(dim) + 0.1 * torch.randn(dim))

    def forward(self, x):
        return x * self.gamma


class PatchEmbed(nn.Module):
    def __init__(self, patch: int, dim: int):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, patch, stride=patch)

    def forward(self, x):
        return self.proj(x).flatten(2).transpose(1, 2)


def _special_tokens(token: torch.Tensor, B: int, S: int) -> torch.Tensor:
    """token [1, 2, X, C] -> [B*S, X, C]: entry 0 for the first frame, entry 1 for the others."""
    first = token[:, :1].expand(B, 1, *token.shape[2:])
    others = token[:, 1:].expand(B, S - 1, *token.shape[2:])
    return torch.cat([first, others], dim=1).reshape(B * S, *token.shape[2:])


class Aggregator(nn.Module):
    def __init__(
        self,
        patch_size: int = 14,
        embed_dim: int = 32,
        depth: int = 3,
        num_heads: int = 4,
        num_register_tokens: int = 2,
    ):
        super().__init__()
        self.patch_embed = PatchEmbed(patch_size, embed_dim)
        self.rope = Rope2D()
        self.position_getter = PositionGetter()
        self.frame_blocks = nn.ModuleList(
            [Block(embed_dim, num_heads, qk_norm=True, rope=self.rope) for _ in range(depth)]
        )
        self.global_blocks = nn.ModuleList(
            [Block(embed_dim, num_heads, qk_norm=True, rope=self.rope) for _ in range(depth)]
        )
        self.depth = depth
        self.aa_order = ["frame", "global"]
        self.aa_block_size = 1
        self.patch_size = patch_size
        self.camera_token = nn.Parameter(torch.randn(1, 2, 1, embed_dim))
        self.register_token = nn.Parameter(torch.randn(1, 2, num_register_tokens, embed_dim))
        self.patch_start_idx = 1 + num_register_tokens
        # As StreamVGGT: the legacy constructor, which puts the buffers on the CPU whatever the default device
        # (the forward moves them to the images' device).
        self.register_buffer(
            "_resnet_mean", torch.FloatTensor([0.485, 0.456, 0.406]).view(1, 1, 3, 1, 1), persistent=False
        )
        self.register_buffer(
            "_resnet_std", torch.FloatTensor([0.229, 0.224, 0.225]).view(1, 1, 3, 1, 1), persistent=False
        )

    def forward(self, images, past_key_values=None, use_cache=False, past_frame_idx=0):
        B, S, _, H, W = images.shape
        frames_so_far = past_key_values[0][0].shape[2] + 1 if (use_cache and past_key_values[0] is not None) else S
        x = ((images - self._resnet_mean.to(images.device)) / self._resnet_std.to(images.device)).reshape(
            B * S, 3, H, W
        )
        patches = self.patch_embed(x)
        if use_cache:
            cam = _special_tokens(self.camera_token, B, frames_so_far)[-1:]
            reg = _special_tokens(self.register_token, B, frames_so_far)[-1:]
        else:
            cam = _special_tokens(self.camera_token, B, S)
            reg = _special_tokens(self.register_token, B, S)
        tokens = torch.cat([cam, reg, patches], dim=1)
        _, P, C = tokens.shape
        pos = self.position_getter(B * S, H // self.patch_size, W // self.patch_size, images.device) + 1
        pos = torch.cat([torch.zeros(B * S, self.patch_start_idx, 2).to(images.device).to(pos.dtype), pos], dim=1)
        outputs = []
        for i in range(self.depth):
            tokens = self.frame_blocks[i](tokens.reshape(B * S, P, C), pos=pos.reshape(B * S, P, 2))
            frame_out = tokens.reshape(B, S, P, C)
            tokens = tokens.reshape(B, S * P, C)
            gpos = pos.reshape(B, S * P, 2)
            if use_cache:
                tokens, kv = self.global_blocks[i](tokens, pos=gpos, past_key_values=past_key_values[i], use_cache=True)
                past_key_values[i] = kv
            else:
                ids = torch.arange(S * P, device=tokens.device) // P
                mask = (ids[:, None] < ids[None, :]).to(tokens.dtype) * torch.finfo(tokens.dtype).min
                tokens = self.global_blocks[i](tokens, pos=gpos, attn_mask=mask)
            outputs.append(torch.cat([frame_out, tokens.reshape(B, S, P, C)], dim=-1))
        if use_cache:
            return outputs, self.patch_start_idx, past_key_values
        return outputs, self.patch_start_idx


class CameraHead(nn.Module):
    def __init__(self, dim_in: int = 64, trunk_depth: int = 2, num_heads: int = 4):
        super().__init__()
        self.trunk_depth = trunk_depth
        self.trunk = nn.Sequential(*[Block(dim_in, num_heads) for _ in range(trunk_depth)])
        self.token_norm = nn.LayerNorm(dim_in)
        self.trunk_norm = nn.LayerNorm(dim_in)
        self.empty_pose_tokens = nn.Parameter(torch.zeros(1, 1, 9))
        self.embed_pose = nn.Linear(9, dim_in)
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim_in, 3 * dim_in))
        self.adaln_norm = nn.LayerNorm(dim_in, elementwise_affine=False)
        self.pose_branch = nn.Linear(dim_in, 9)

    def forward(self, aggregated_tokens_list, num_iterations=4, past_key_values_camera=None, use_cache=False):
        tokens = self.token_norm(aggregated_tokens_list[-1][:, :, 0])
        if use_cache:
            return self.trunk_fn(tokens, num_iterations, past_key_values_camera, use_cache)
        return self.trunk_fn(tokens, num_iterations, None, use_cache)

    def trunk_fn(self, pose_tokens, num_iterations, past_key_values_camera, use_cache):
        B, S, C = pose_tokens.shape
        pred = None
        preds = []
        for _ in range(num_iterations):
            source = self.empty_pose_tokens.expand(B, S, -1) if pred is None else pred.detach()
            shift, scale, gate = self.modulation(self.embed_pose(source)).chunk(3, dim=-1)
            x = gate * (self.adaln_norm(pose_tokens) * (1 + scale) + shift) + pose_tokens
            if use_cache:
                for idx in range(self.trunk_depth):
                    x, kv = self.trunk[idx](x, past_key_values=past_key_values_camera[idx], use_cache=True)
                    past_key_values_camera[idx] = kv
            else:
                ids = torch.arange(S, device=x.device)
                mask = (ids[:, None] < ids[None, :]).to(x.dtype) * torch.finfo(x.dtype).min
                for idx in range(self.trunk_depth):
                    x = self.trunk[idx](x, attn_mask=mask)
            delta = self.pose_branch(self.trunk_norm(x))
            pred = delta if pred is None else pred + delta
            preds.append(pred)
        return (preds, past_key_values_camera) if use_cache else preds


class DepthHead(nn.Module):
    """Per-patch linear prediction upsampled to the image: (value [B, S, H, W, C], conf [B, S, H, W])."""

    def __init__(self, dim_in: int, output_dim: int, patch_size: int = 14):
        super().__init__()
        self.patch_size = patch_size
        self.linear = nn.Linear(dim_in, output_dim)

    def forward(self, aggregated_tokens_list, images, patch_start_idx):
        B, S, _, H, W = images.shape
        x = self.linear(aggregated_tokens_list[-1][:, :, patch_start_idx:])
        h, w = H // self.patch_size, W // self.patch_size
        x = x.reshape(B * S, h, w, -1).permute(0, 3, 1, 2)
        x = F.interpolate(x, size=(H, W), mode="bilinear", align_corners=False)
        x = x.permute(0, 2, 3, 1).reshape(B, S, H, W, -1)
        return torch.exp(x[..., :-1]), 1 + torch.exp(x[..., -1])


class FakeStreamVGGT(nn.Module):
    def __init__(self, embed_dim: int = 32, depth: int = 3, num_heads: int = 4, trunk_depth: int = 2):
        super().__init__()
        self.aggregator = Aggregator(embed_dim=embed_dim, depth=depth, num_heads=num_heads)
        self.camera_head = CameraHead(dim_in=2 * embed_dim, trunk_depth=trunk_depth, num_heads=num_heads)
        self.depth_head = DepthHead(2 * embed_dim, 2)
        self.point_head = DepthHead(2 * embed_dim, 4)

    def inference(self, frames):
        """StreamVGGT's streaming loop: per frame, aggregator and camera head with their caches."""
        past = [None] * self.aggregator.depth
        past_camera = [None] * self.camera_head.trunk_depth
        results = []
        for i, frame in enumerate(frames):
            images = frame["img"].unsqueeze(0)
            tokens, start, past = self.aggregator(images, past_key_values=past, use_cache=True, past_frame_idx=i)
            poses, past_camera = self.camera_head(tokens, past_key_values_camera=past_camera, use_cache=True)
            depth, conf = self.depth_head(tokens, images=images, patch_start_idx=start)
            results.append(
                {
                    "camera_pose": poses[-1][:, 0],
                    "depth": depth[:, 0],
                    "depth_conf": conf[:, 0],
                    "tokens": [t.clone() for t in tokens],
                }
            )
        return results

"""FrameKVCache: a bounded, frame-level KV memory in a static pool, selected per layer by k-center.

Storage. Per layer, keys and values live in one pool ``[L, B, H, P, N, D]`` of P frame slots, allocated
once. ``update`` writes the incoming frame into the slot the last ``end_frame`` freed and returns the
layer's pool as a view ``[B, H, P*N, D]``: attention order over keys does not matter, so slots are never
compacted and nothing is concatenated, gathered or recomputed. The attention length is ``P*N`` from the
first frame on; until every slot holds a frame, :meth:`FrameKVCache.attn_mask` masks the empty ones.

Selection. ``end_frame`` registers the frame in every layer, computes all layers' prototypes and
distance rows at once, lets the anchor tier decide promotion, then applies the mid-term policy; each
group (layer x stream) frees at most one slot, which the next frame is written to. All of this reads
and writes small device tensors only, so after the pool is full a frame step performs no host sync.
"""

from __future__ import annotations

import torch

from fvkv import ops
from fvkv._pooled import PooledKVCache
from fvkv.anchors import AnchorTier
from fvkv.config import FrameKVConfig, FrameStats
from fvkv.policies import Candidates, make_policy
from fvkv.reference import masked_argbest

# Tier of each slot (int8 codes in ``slot_tier``).
EMPTY, FIRST, ANCHOR, MID = 0, 1, 2, 3

_STATE_KEYS = ("k_pool", "v_pool", "proto", "dist", "slot_frame", "slot_tier", "write_slot", "step")


class FrameKVCache(PooledKVCache):
    """Bounded frame-level KV cache for the global-attention layers of a streaming transformer.

    Parameters
    ----------
    cfg : FrameKVConfig
    device : torch.device or str
        Where the pool lives; every input must already be there.

    Notes
    -----
    Use per frame: ``k_all, v_all = cache.update(k_new, v_new, l)`` for every layer ``l`` (any order),
    attend with ``attn_mask=cache.attn_mask()``, then ``cache.end_frame(stats_or_None)``.
    """

    def __init__(self, cfg: FrameKVConfig, device: torch.device | str = "cpu"):
        super().__init__(cfg, device)
        if cfg.policy == "token_diversity":
            raise ValueError("policy='token_diversity' is token-level storage: use fvkv.token_cache.TokenKVCache")
        L, B, H, P = cfg.num_layers, cfg.batch_size, cfg.num_heads, cfg.num_slots
        N, D = cfg.tokens_per_frame, cfg.head_dim
        self.k_pool = torch.zeros(L, B, H, P, N, D, dtype=cfg.dtype, device=device)
        self.v_pool = torch.zeros_like(self.k_pool)
        self.device = self.k_pool.device
        i64 = dict(dtype=torch.long, device=self.device)
        self.proto = torch.zeros(L, B, P, D, dtype=torch.float32, device=self.device)
        self.dist = torch.zeros(L, B, P, P, dtype=torch.float32, device=self.device)
        self.slot_frame = torch.full((L, B, P), -1, **i64)
        self.slot_tier = torch.zeros(L, B, P, dtype=torch.int8, device=self.device)
        self.write_slot = torch.zeros(L, B, **i64)
        self.step = torch.zeros((), **i64)
        self.anchors = AnchorTier(cfg, self.device)
        self.policy = make_policy(cfg.policy, cfg.seed)
        self._mask = torch.zeros(B, 1, 1, P * N, dtype=torch.bool, device=self.device)
        self._slot_ids = torch.arange(P, **i64)
        self._layer_col = torch.arange(L, **i64)[:, None]
        self._layer_ids = self._layer_col.expand(L, B).reshape(L * B)
        self._stream_ids = torch.arange(B, **i64).repeat(L)
        self._rows = torch.arange(B, **i64)
        self._no_promotion = torch.zeros(B, dtype=torch.bool, device=self.device)
        self._no_drop = torch.full((B,), -1, **i64)
        self._k_views = [self.k_pool[l].view(B, H, P * N, D) for l in range(L)]
        self._v_views = [self.v_pool[l].view(B, H, P * N, D) for l in range(L)]
        self._writers = None  # per-layer Triton frame writers (kernels.paged.FrameWriter), made when first needed

    @staticmethod
    def _triton_unsupported(cfg: FrameKVConfig) -> str | None:
        # The fused end_frame reduces prototypes with the segment-mean kernels, so it has their head-dim limit.
        return ops.triton_head_dim_unsupported(cfg.head_dim)

    # ------------------------------------------------------------------ hot path
    def _write(self, layer_idx: int, key_states: torch.Tensor, value_states: torch.Tensor) -> None:
        if self.backend == "triton":
            if self._writers is None:  # built at the first write: constructing a cache does not import triton
                from fvkv.kernels.paged import FrameWriter

                self._writers = [FrameWriter(self.k_pool[l], self.v_pool[l], self.write_slot[l])
                                 for l in range(self.cfg.num_layers)]
            self._writers[layer_idx](key_states, value_states)
        else:
            slots = self.write_slot[layer_idx]
            self.k_pool[layer_idx][self._rows, :, slots] = key_states
            self.v_pool[layer_idx][self._rows, :, slots] = value_states

    # ------------------------------------------------------------------ selection
    def _select(self, stats: FrameStats | None) -> None:
        cfg = self.cfg
        if cfg.num_anchors:
            promote, dropped = self.anchors.decide(stats, self.step)
        else:
            promote, dropped = self._no_promotion, self._no_drop
        if self.backend == "triton":
            from fvkv.kernels.end_frame import end_frame

            end_frame(self, promote, dropped, has_anchors=cfg.num_anchors > 0)
            return
        L, B, P, D = cfg.num_layers, cfg.batch_size, cfg.num_slots, cfg.head_dim
        G = L * B
        new_slot = self.write_slot.reshape(G)
        frames = self.slot_frame.view(G, P)
        tiers = self.slot_tier.view(G, P)
        is_new = self._slot_ids == new_slot[:, None]

        frames.copy_(torch.where(is_new, self.step, frames))
        tiers.masked_fill_(is_new, MID)
        if cfg.keep_first:
            tiers.masked_fill_(is_new & (self.step == 0), FIRST)

        proto_new = self._prototypes()
        protos = self.proto.view(G, P, D)
        protos.copy_(torch.where(is_new[:, :, None], proto_new[:, None, :], protos))
        row = ops.cosine_distance(protos, proto_new[:, None, :], backend=self.backend)[:, :, 0]
        dist = self.dist.view(G, P, P)
        dist.copy_(torch.where(is_new[:, :, None], row[:, None, :], dist))
        dist.copy_(torch.where(is_new[:, None, :], row[:, :, None], dist))

        promote = promote.repeat(L)
        dropped = dropped.repeat(L)
        tiers.masked_fill_(is_new & promote[:, None], ANCHOR)
        drop_mask = (tiers == ANCHOR) & (frames == dropped[:, None]) & (dropped[:, None] >= 0)
        drop_slot = torch.where(drop_mask.any(dim=1), masked_argbest(frames.double(), drop_mask, frames), -1)

        valid = tiers == MID
        need_evict = valid.sum(dim=1) > cfg.mid_capacity
        newer = ((frames[:, None, :] > frames[:, :, None]) & valid[:, None, :]).sum(dim=2)
        protected = valid & (newer < max(cfg.recent, 1))
        evict = self.policy.evict(Candidates(
            dist=dist, valid=valid, frame=frames, new_slot=new_slot, protected=protected,
            layer=self._layer_ids, stream=self._stream_ids, step=self.step,
            capacity=cfg.mid_capacity))
        freed = torch.where(need_evict, evict, drop_slot)

        is_freed = (self._slot_ids == freed[:, None]) & (freed[:, None] >= 0)
        tiers.masked_fill_(is_freed, EMPTY)
        frames.masked_fill_(is_freed, -1)
        first_empty = masked_argbest(self._slot_ids.double().expand(G, P), tiers == EMPTY,
                                     self._slot_ids.expand(G, P), largest=False)
        self.write_slot.view(G).copy_(torch.where(freed >= 0, freed, first_empty))
        self.step += 1

    def _prototypes(self) -> torch.Tensor:
        """Prototypes ``[L*B, D]`` of the frame just written, read from every layer's write slot."""
        # The Triton backend never comes here: its fused end_frame reads the prototypes from the pool itself.
        keys = self.k_pool[self._layer_col, self._rows[None, :], :, self.write_slot]  # [L, B, H, N, D]
        return ops.segment_mean(keys.flatten(0, 1), backend="torch")

    @property
    def warmup_replayable(self) -> bool:
        """Without anchors the fill level follows from the frame count; with them it is read from the device."""
        return self.cfg.num_anchors == 0

    def _pool_full(self) -> bool:
        if self.cfg.num_anchors == 0:
            # Without anchors the fill level is known on the host: one new frame per step until
            # first frame + mid-term bank are occupied.
            return self._frames_seen >= self.cfg.num_slots - 1
        # Anchors fill when the data says so: read the empty count (one sync per frame, warm-up only).
        return int((self.slot_tier[0] == EMPTY).sum()) <= self.cfg.batch_size

    def _refresh_mask(self) -> None:
        occupied = (self.slot_tier[0] != EMPTY) | (self._slot_ids == self.write_slot[0][:, None])
        B, P, N = self.cfg.batch_size, self.cfg.num_slots, self.cfg.tokens_per_frame
        self._mask.view(B, P, N).copy_(occupied[:, :, None].expand(B, P, N))

    # ------------------------------------------------------------------ inspection
    def frame_ids(self, layer_idx: int) -> torch.Tensor:
        """Stream indices of the frames layer ``layer_idx`` retains (sorted; a host sync).

        Returns
        -------
        LongTensor[B, n]
            n = the largest count over streams; streams that retain fewer are padded with -1 at the end.
        """
        self._check_layer(layer_idx)
        return self._sorted_ids(self.slot_frame[layer_idx])

    def tiers(self, layer_idx: int) -> dict[str, torch.Tensor]:
        """Frames of each tier of one layer: ``{"first", "anchors", "mid"}`` -> list of LongTensor per stream."""
        frames, tiers = self.slot_frame[layer_idx].cpu(), self.slot_tier[layer_idx].cpu()
        out = {}
        for name, code in (("first", FIRST), ("anchors", ANCHOR), ("mid", MID)):
            out[name] = [frames[b][tiers[b] == code].sort().values for b in range(self.cfg.batch_size)]
        return out

    # ------------------------------------------------------------------ state
    def _state_tensors(self) -> dict[str, torch.Tensor]:
        tensors = {name: getattr(self, name) for name in _STATE_KEYS}
        tensors.update(self.anchors.tensors())
        return tensors

    def _clear(self) -> None:
        self.k_pool.zero_()
        self.v_pool.zero_()
        self.proto.zero_()
        self.dist.zero_()
        self.slot_frame.fill_(-1)
        self.slot_tier.zero_()
        self.write_slot.zero_()
        self.step.zero_()
        self.anchors.reset()
        self._mask.zero_()

"""Token-level retention under the same budget (InfiniteVGGT's rule), for comparisons with frame-level memory.

Per layer the pool holds ``T = (keep_first + M + 1) * N`` token slots: exactly as many keys as a frame
cache with M mid-term frames. After each frame the candidates are every retained token of the layer
(the first frame's excepted, when kept) plus the new frame's N tokens; each candidate's key is
L2-normalised and scored by its cosine to the (normalised) mean of the candidates, and the ``M * N``
lowest scores -- the most diverse keys -- stay. By default one selection is shared by all heads (the
score is averaged over heads); ``token_per_head=True`` selects per head. The slots the evicted tokens
free take the next frame's tokens, so the attention input keeps one static shape.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from fvkv import reference
from fvkv._pooled import PooledKVCache
from fvkv.config import FrameKVConfig, FrameStats
from fvkv.policies import TOKEN, policy_names, storage_kind

#: State-dict key -> attribute of each state tensor.
_STATE_KEYS = {
    "k_pool": "_k_pool",
    "v_pool": "_v_pool",
    "slot_frame": "_slot_frame",
    "slot_token": "_slot_token",
    "write_idx": "_write_idx",
    "step": "_step",
}


class TokenKVCache(PooledKVCache):
    """Bounded token-level KV cache (``policy="token_diversity"``), on the torch path.

    Parameters
    ----------
    cfg : FrameKVConfig
        With ``policy="token_diversity"`` (``num_anchors=0``, ``recent=0``).
    device : torch.device or str
    """

    def __init__(self, cfg: FrameKVConfig, device: torch.device | str = "cpu"):
        super().__init__(cfg, device)
        if storage_kind(cfg.policy) != TOKEN:
            raise ValueError(
                f"TokenKVCache needs a token-level policy (one of {policy_names(TOKEN)}), got policy={cfg.policy!r}: "
                "fvkv.make_cache(cfg, device) builds the cache it needs"
            )
        L, B, H, N, D = cfg.num_layers, cfg.batch_size, cfg.num_heads, cfg.tokens_per_frame, cfg.head_dim
        T = cfg.num_slots * N
        S = H if cfg.token_per_head else 1  # selections per layer and stream
        self.num_tokens = T
        self._k_pool = torch.zeros(L, B, H, T, D, dtype=cfg.dtype, device=device)
        self._v_pool = torch.zeros_like(self._k_pool)
        self.device = self._k_pool.device
        i64 = dict(dtype=torch.long, device=self.device)
        self._slot_frame = torch.full((L, B, S, T), -1, **i64)
        self._slot_token = torch.full((L, B, S, T), -1, **i64)
        self._write_idx = torch.arange(N, **i64).expand(L, B, S, N).clone()
        self._step = torch.zeros(B, **i64)  # per lane
        self._slot_ids = torch.arange(T, **i64)
        self._token_ids = torch.arange(N, **i64)
        self._mask = torch.zeros(B, S, 1, T, dtype=torch.bool, device=self.device)
        self._k_views = [self._k_pool[l] for l in range(L)]
        self._v_views = [self._v_pool[l] for l in range(L)]

    def _write(self, layer_idx: int, key_states: torch.Tensor, value_states: torch.Tensor) -> None:
        H, D = self.cfg.num_heads, self.cfg.head_dim
        idx = self._write_idx[layer_idx].expand(-1, H, -1)[..., None].expand(-1, -1, -1, D)  # [B, H, N, D]
        self._k_pool[layer_idx].scatter_(2, idx, key_states)
        self._v_pool[layer_idx].scatter_(2, idx, value_states)

    def _select(self, stats: FrameStats | None) -> None:
        cfg = self.cfg
        L, T = cfg.num_layers, self.num_tokens
        self._slot_frame.scatter_(3, self._write_idx, self._step[None, :, None, None].expand_as(self._write_idx))
        self._slot_token.scatter_(3, self._write_idx, self._token_ids.expand_as(self._write_idx))
        frames = self._slot_frame
        candidate = frames >= 0
        if cfg.keep_first:
            candidate &= frames != 0

        score = torch.stack([self._scores(l, candidate[l]) for l in range(L)])
        score = score.masked_fill(~candidate, float("inf"))

        # Rank candidates by (score, frame, slot): the lowest M*N stay, ties keep the older token.
        order = (frames.clamp_min(0) * T + self._slot_ids).argsort(dim=3)
        order = order.gather(3, score.gather(3, order).argsort(dim=3, stable=True))
        rank = torch.empty_like(order).scatter_(3, order, self._slot_ids.expand_as(order))
        evict = candidate & (rank >= cfg.mid_capacity * cfg.tokens_per_frame)
        frames.masked_fill_(evict, -1)
        self._slot_token.masked_fill_(evict, -1)

        # The next frame goes to the lowest free slots (exactly N are free in steady state).
        free_first = (frames >= 0).to(torch.int8).argsort(dim=3, stable=True)
        self._write_idx.copy_(free_first[..., : cfg.tokens_per_frame])
        self._step += 1

    def _scores(self, layer: int, candidate: torch.Tensor) -> torch.Tensor:
        """Cosine of each normalised key to the normalised mean candidate key: [B, 1 or H, T].

        One layer at a time, so the fp32 copy of the keys is one layer's, not the whole pool's.
        """
        # Max-abs scaled before the norm (reference.floor_normalize, F.normalize's x / max(|x|, 1e-12)): the norm of
        # finite keys near 1e20 overflows fp32 and F.normalize would make them 0.
        unit = reference.floor_normalize(self._k_pool[layer].float(), reference.NORM_FLOOR)  # [B, H, T, D]
        weights = candidate.expand_as(unit[..., 0])
        # A where, not a product with 0/1 weights: an empty slot's key (whatever it holds) must not reach the mean.
        mean = torch.where(weights[..., None], unit, 0.0).sum(dim=2) / weights.sum(dim=2, keepdim=True).clamp_min(1)
        score = (unit * F.normalize(mean, dim=-1)[:, :, None, :]).sum(dim=-1)
        return score.mean(dim=1, keepdim=True) if candidate.shape[1] == 1 else score  # shared by heads

    def _refresh_mask(self) -> None:
        # Every layer fills the same slots until the pool is full (nothing is evicted before).
        occupied = self._slot_frame[0] >= 0
        occupied.scatter_(2, self._write_idx[0], True)
        self._mask.copy_(occupied[:, :, None, :])

    def _pool_full(self) -> bool:
        return self._frames_seen - self._fill_origin >= self.cfg.num_slots - 1

    def _state_tensors(self) -> dict[str, torch.Tensor]:
        return {name: getattr(self, attr) for name, attr in _STATE_KEYS.items()}

    def _held_entries(self, tensors: dict[str, torch.Tensor], updated: list[bool]) -> torch.Tensor:
        # slot_frame [L, B, S, T] (S: 1, or H with per-head selection) and write_idx [L, B, S, N] against the
        # pool [L, B, H, T, D]; the current frame's tokens are in the write slots of the updated layers.
        frames = tensors["slot_frame"]
        current = torch.zeros_like(frames, dtype=torch.bool).scatter_(3, tensors["write_idx"], True)
        current &= torch.tensor(updated, device=frames.device)[:, None, None, None]
        return ((frames >= 0) | current)[..., None]

    def _check_state_values(self, tensors: dict[str, torch.Tensor], frames_seen: int, full: bool) -> None:
        cfg = self.cfg
        self._require_step(tensors, "step", frames_seen)
        self._require_range(tensors, "write_idx", 0, self.num_tokens, "token slot indices")
        self._require_range(tensors, "slot_frame", -1, max(frames_seen, 1), "frame indices (-1: empty)")
        self._require_range(tensors, "slot_token", -1, cfg.tokens_per_frame, "token indices (-1: empty)")
        if not torch.equal(tensors["slot_frame"] < 0, tensors["slot_token"] < 0):
            raise ValueError("state_dict['slot_frame'] and state_dict['slot_token'] disagree on which slots are empty")
        self._check_token_tables(tensors)
        filled = int(tensors["step"].min()) >= cfg.num_slots - 1
        if full != filled and not self._lane_was_reset(full, filled, tensors, frames_seen):
            raise ValueError(
                f"state_dict['full'] ({full}) disagrees with state_dict['step'] ({tensors['step'].tolist()}): "
                f"the pool is full once every lane's frame counter reaches {cfg.num_slots - 1}"
            )

    def _check_token_tables(self, tensors: dict[str, torch.Tensor]) -> None:
        """The token tables describe a stream this cache could have made (their ranges are checked already).

        Per layer, lane and selection: every frame below the lane's own counter, no (frame, token) held twice, the
        first frame's N tokens all held in every lane past its frame 0 (with ``keep_first``: never evicted), and
        the N write slots distinct and empty (the next frame goes there: a held token would be lost).
        """
        cfg = self.cfg
        N, T = cfg.tokens_per_frame, self.num_tokens
        frames, tokens, write, step = (tensors[k] for k in ("slot_frame", "slot_token", "write_idx", "step"))
        if bool((frames >= step[None, :, None, None]).any()):
            raise ValueError(
                f"state_dict['slot_frame'] holds a frame its lane has not seen yet (lane counters state_dict['step'] "
                f"= {step.tolist()})"
            )
        key = torch.where(frames >= 0, frames * N + tokens, -1).sort(dim=-1).values
        if bool(((key[..., 1:] == key[..., :-1]) & (key[..., 1:] >= 0)).any()):
            raise ValueError("state_dict['slot_frame'] and state_dict['slot_token'] hold one token of a frame twice")
        if cfg.keep_first:
            firsts = (frames == 0).sum(dim=-1)
            if bool((firsts != torch.where(step > 0, N, 0)[None, :, None]).any()):
                raise ValueError(
                    f"state_dict['slot_frame'] must hold the first frame's {N} tokens in every lane past its frame 0 "
                    "(keep_first: they are never evicted)"
                )
        ordered = write.sort(dim=-1).values
        held = frames.gather(-1, write) >= 0
        if bool((ordered[..., 1:] == ordered[..., :-1]).any()) or bool(held.any()):
            raise ValueError(
                f"state_dict['write_idx'] must hold {N} distinct empty token slots of the {T} per layer and lane "
                "(the next frame's): a held token would be overwritten"
            )

    def _clear(self) -> None:
        self._k_pool.zero_()
        self._v_pool.zero_()
        self._slot_frame.fill_(-1)
        self._slot_token.fill_(-1)
        self._write_idx.copy_(self._token_ids.expand_as(self._write_idx))
        self._step.zero_()
        self._mask.zero_()

    def _clear_lanes(self, lanes: torch.Tensor) -> None:
        # A reset lane's K/V are zeroed, as in a fresh pool: masked entries still poison SDPA's softmax when they
        # hold NaN, and the scores must see what a fresh stream's would.
        self._k_pool.masked_fill_(lanes[None, :, None, None, None], 0)
        self._v_pool.masked_fill_(lanes[None, :, None, None, None], 0)
        rows = lanes[None, :, None, None]
        self._slot_frame.masked_fill_(rows, -1)
        self._slot_token.masked_fill_(rows, -1)
        self._write_idx.copy_(torch.where(rows, self._token_ids.expand_as(self._write_idx), self._write_idx))
        self._step.masked_fill_(lanes, 0)

    # ------------------------------------------------------------------ inspection
    def token_frames(self, layer_idx: int) -> torch.Tensor:
        """Frame index of the token in every slot of one layer's pool view (the T keys ``update`` returns).

        Returns
        -------
        LongTensor[B, S, T]
            A new tensor (a copy, no host sync); -1 for an empty slot. S = H with ``token_per_head=True``
            (one selection per head), else 1 (shared by the heads), as in ``FrameKVCache.token_frames``.
        """
        self._check_layer(layer_idx)
        return self._slot_frame[layer_idx].clone()

    def retained_tokens(self, layer_idx: int) -> torch.Tensor:
        """(frame, token index) of every slot, LongTensor[B, 1 or H, T, 2] (a new tensor; -1: empty)."""
        self._check_layer(layer_idx)
        return torch.stack([self._slot_frame[layer_idx], self._slot_token[layer_idx]], dim=-1)

    def frame_ids(self, layer_idx: int) -> torch.Tensor:
        """Frames with at least one retained token in layer ``layer_idx``: LongTensor[B, n], -1 padded."""
        self._check_layer(layer_idx)
        return self._sorted_ids(self._slot_frame[layer_idx])

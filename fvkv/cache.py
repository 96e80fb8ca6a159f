"""FrameKVCache: a bounded, frame-level KV memory in a static pool, selected per layer by k-center.

Storage. Per layer, keys and values live in one pool ``[L, B, H, P, N, D]`` of P frame slots, allocated
once. ``update`` writes the incoming frame into the slot the last ``end_frame`` freed and returns the
layer's pool as a view ``[B, H, P*N, D]``: attention order over keys does not matter, so slots are never
compacted and nothing is concatenated, gathered or recomputed. The attention length is ``P*N`` from the
first frame on; until every slot holds a frame, :meth:`FrameKVCache.attn_mask` masks the empty ones.

Selection. ``end_frame`` lets the anchor tier decide promotion, then runs a :class:`FrameSelector`: it
registers the frame in every layer, computes all layers' prototypes and distance rows at once and applies
the mid-term policy; each group (layer x stream) frees at most one slot, which the next frame is written
to. The selection state is one :class:`fvkv._selection.SelectionState` of small device tensors, so after
the pool is full a frame step performs no host sync. On the Triton path the whole step is the fused
``fvkv.kernels.end_frame`` kernel; on the torch path it is the batched tensor code below, which calls the
references of :mod:`fvkv.ops` directly (the cache produces their inputs itself).
"""

from __future__ import annotations

import contextlib

import torch

from fvkv import reference
from fvkv._fill_probe import FillProbe
from fvkv._pooled import PooledKVCache
from fvkv._selection import SelectionRule, SelectionState
from fvkv._spec import Tier, end_frame_slots_unsupported, head_dim_unsupported
from fvkv.anchors import AnchorTier
from fvkv.config import FrameKVConfig, FrameStats
from fvkv.factory import cache_class
from fvkv.policies import FRAME, Candidates, MidPolicy, make_policy, policy_class, storage_kind
from fvkv.reference import masked_argbest

# Tier codes as plain ints (tensor fills and comparisons take Python scalars).
_EMPTY, _FIRST, _ANCHOR, _MID = int(Tier.EMPTY), int(Tier.FIRST), int(Tier.ANCHOR), int(Tier.MID)


def kernel_code_of(policy: str):
    """The ``fvkv._spec.PolicyCode`` of the fused Triton end_frame's branch for ``policy``, or None if it has none."""
    return getattr(policy_class(policy), "kernel_code", None)


class FrameSelector:
    """The selection step of every layer and stream: what ``FrameKVCache.end_frame`` runs after its checks.

    It registers the frame just written in every layer, computes its prototype and distance row, applies the
    anchor tier's decision and the mid-term policy, frees the evicted slot and picks the next write slot, all
    in place on a :class:`fvkv._selection.SelectionState`. No host synchronisation; the same device work
    every frame once the pool is full (capturable in a CUDA graph, traceable by ``torch.compile``).

    Parameters
    ----------
    cfg : FrameKVConfig
    device : torch.device or str
    backend : str
        ``"torch"`` (batched tensor code) or ``"triton"`` (the fused ``fvkv.kernels.end_frame`` kernel), as
        resolved (see :func:`fvkv.backend.resolve_backend`).

    Raises
    ------
    ValueError
        ``backend="triton"`` for a policy without a branch in the fused kernel (its ``kernel_code`` is None).
    """

    def __init__(self, cfg: FrameKVConfig, device: torch.device | str, backend: str):
        if backend not in ("torch", "triton"):
            raise ValueError(f"backend must be 'torch' or 'triton' (resolved), got {backend!r}")
        code = kernel_code_of(cfg.policy)
        if backend == "triton" and code is None:
            raise ValueError(f"policy {cfg.policy!r} has no branch in the fused Triton end_frame; use backend='torch'")
        self.cfg = cfg
        self.backend = backend
        #: The scalars of the step (the kernel's compile-time constants).
        self.rule: SelectionRule = SelectionRule.for_config(cfg, code)
        #: The mid-term policy of the torch path.
        self.policy: MidPolicy = make_policy(cfg.policy, cfg.seed)
        L, B, P = cfg.num_layers, cfg.batch_size, cfg.num_slots
        i64 = dict(dtype=torch.long, device=device)
        self._slot_ids = torch.arange(P, **i64)
        self._layer_col = torch.arange(L, **i64)[:, None]
        self._layer_ids = self._layer_col.expand(L, B).reshape(L * B)
        self._stream_ids = torch.arange(B, **i64).repeat(L)
        self._rows = torch.arange(B, **i64)

    def __call__(
        self, k_pool: torch.Tensor, state: SelectionState, promote: torch.Tensor, dropped: torch.Tensor
    ) -> None:
        """Close the frame just written to ``k_pool`` at ``state.write_slot``; ``state`` is updated in place.

        Parameters
        ----------
        k_pool : Tensor[L, B, H, P, N, D]
            The K pool (read only).
        state : SelectionState
            Of shape ``(L, B, P, D)``.
        promote : BoolTensor[B]
            Whether the frame becomes a historical anchor (the anchor tier's decision; all False without anchors).
        dropped : LongTensor[B]
            The historical anchor that leaves the tier per stream, -1 for none.
        """
        if self.backend == "triton":
            from fvkv.kernels.end_frame import end_frame

            end_frame(k_pool, state, self.rule, promote, dropped)
            return
        rule = self.rule
        L, B, P, D = state.shape
        G = L * B
        new_slot = state.write_slot.reshape(G)
        frames = state.slot_frame.view(G, P)
        tiers = state.slot_tier.view(G, P)
        step = state.step.repeat(L)  # [G]: each group's lane's own frame index (g = layer * B + stream)
        is_new = self._slot_ids == new_slot[:, None]

        frames.copy_(torch.where(is_new, step[:, None], frames))
        tiers.masked_fill_(is_new, _MID)
        if rule.keep_first:
            tiers.masked_fill_(is_new & (step == 0)[:, None], _FIRST)

        keys = k_pool[self._layer_col, self._rows[None, :], :, state.write_slot]  # [L, B, H, N, D]
        proto_new = reference.segment_mean(keys.flatten(0, 1))
        protos = state.proto.view(G, P, D)
        protos.copy_(torch.where(is_new[:, :, None], proto_new[:, None, :], protos))
        row = reference.snap_ties(reference.cosine_distance(protos, proto_new[:, None, :])[:, :, 0], rule.tie_eps)
        dist = state.dist.view(G, P, P)
        dist.copy_(torch.where(is_new[:, :, None], row[:, None, :], dist))
        dist.copy_(torch.where(is_new[:, None, :], row[:, :, None], dist))

        promote = promote.repeat(L)
        dropped = dropped.repeat(L)
        tiers.masked_fill_(is_new & promote[:, None], _ANCHOR)
        drop_mask = (tiers == _ANCHOR) & (frames == dropped[:, None]) & (dropped[:, None] >= 0)
        drop_slot = torch.where(drop_mask.any(dim=1), masked_argbest(frames.double(), drop_mask, frames), -1)

        valid = tiers == _MID
        need_evict = valid.sum(dim=1) > rule.mid_capacity
        newer = ((frames[:, None, :] > frames[:, :, None]) & valid[:, None, :]).sum(dim=2)
        protected = valid & (newer < rule.reserve)  # fvkv._spec.protected_newest: the newest and `recent` newest
        evict = self.policy.evict(
            Candidates(
                dist=dist,
                valid=valid,
                frame=frames,
                new_slot=new_slot,
                protected=protected,
                layer=self._layer_ids,
                stream=self._stream_ids,
                step=step,
                capacity=rule.mid_capacity,
            )
        )
        freed = torch.where(need_evict, evict, drop_slot)

        is_freed = (self._slot_ids == freed[:, None]) & (freed[:, None] >= 0)
        tiers.masked_fill_(is_freed, _EMPTY)
        frames.masked_fill_(is_freed, -1)
        first_empty = masked_argbest(
            self._slot_ids.double().expand(G, P), tiers == _EMPTY, self._slot_ids.expand(G, P), largest=False
        )
        state.write_slot.view(G).copy_(torch.where(freed >= 0, freed, first_empty))
        state.step.add_(1)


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

    The selection state is read through accessors that return live views of the cache's tensors (do not
    write them): :meth:`slot_frames`, :meth:`slot_tiers`, :meth:`write_slots`, :attr:`selection_state`,
    :attr:`k_pool`, :attr:`v_pool`; :meth:`slot_occupied` and :meth:`token_frames` compute new tensors
    from them. None reads a value back to the host.
    """

    def __init__(self, cfg: FrameKVConfig, device: torch.device | str = "cpu"):
        if isinstance(cfg, FrameKVConfig) and storage_kind(cfg.policy) != FRAME:
            raise ValueError(
                f"policy={cfg.policy!r} is {storage_kind(cfg.policy)}-level storage, which FrameKVCache does not "
                f"hold: fvkv.make_cache(cfg, device) builds the {cache_class(cfg.policy).__name__} it needs"
            )
        super().__init__(cfg, device)
        L, B, H, P = cfg.num_layers, cfg.batch_size, cfg.num_heads, cfg.num_slots
        N, D = cfg.tokens_per_frame, cfg.head_dim
        self._k_pool = torch.zeros(L, B, H, P, N, D, dtype=cfg.dtype, device=device)
        self._v_pool = torch.zeros_like(self._k_pool)
        self.device = self._k_pool.device
        self._state = SelectionState.empty(L, B, P, D, self.device)
        self._anchors = AnchorTier(cfg, self.device)
        self._selector = FrameSelector(cfg, self.device, self.backend)
        self._mask = torch.zeros(B, 1, 1, P * N, dtype=torch.bool, device=self.device)
        self._slot_ids = torch.arange(P, dtype=torch.long, device=self.device)
        self._rows = torch.arange(B, dtype=torch.long, device=self.device)
        self._no_promotion = torch.zeros(B, dtype=torch.bool, device=self.device)
        self._no_drop = torch.full((B,), -1, dtype=torch.long, device=self.device)
        self._k_views = [self._k_pool[l].view(B, H, P * N, D) for l in range(L)]
        self._v_views = [self._v_pool[l].view(B, H, P * N, D) for l in range(L)]
        self._writers = None  # per-layer Triton frame writers (kernels.paged.FrameWriter), made when first needed
        self._fill_probe = FillProbe(self.device)

    @staticmethod
    def _triton_unsupported(cfg: FrameKVConfig) -> str | None:
        # The fused end_frame reduces prototypes with the segment-mean kernels, so it has their head-dim limit;
        # it holds a group's slots x slots distances in registers, so it has a slot limit; and it runs the
        # policy in one of its branches, so the policy needs one.
        reason = head_dim_unsupported(cfg.head_dim) or end_frame_slots_unsupported(cfg.num_slots)
        if reason is None and storage_kind(cfg.policy) == FRAME and kernel_code_of(cfg.policy) is None:
            reason = f"policy {cfg.policy!r} has no branch in the fused Triton end_frame (its kernel_code is None)"
        return reason

    # ------------------------------------------------------------------ hot path
    def _write(self, layer_idx: int, key_states: torch.Tensor, value_states: torch.Tensor) -> None:
        if self.backend == "triton":
            if self._writers is None:  # built at the first write: constructing a cache does not import triton
                from fvkv.kernels.paged import FrameWriter

                self._writers = [
                    FrameWriter(self._k_pool[l], self._v_pool[l], self._state.write_slot[l])
                    for l in range(self.cfg.num_layers)
                ]
            self._writers[layer_idx](key_states, value_states)
        else:
            slots = self._state.write_slot[layer_idx]
            self._k_pool[layer_idx][self._rows, :, slots] = key_states
            self._v_pool[layer_idx][self._rows, :, slots] = value_states

    # ------------------------------------------------------------------ selection
    def _select(self, stats: FrameStats | None) -> None:
        if self.cfg.num_anchors:
            promote, dropped = self._anchors.decide(stats, self._state.step)
        else:
            promote, dropped = self._no_promotion, self._no_drop
        self._selector(self._k_pool, self._state, promote, dropped)

    def _pool_full(self) -> bool:
        if self.cfg.num_anchors == 0:
            # Without anchors the fill level is known on the host: one new frame per step until
            # first frame + mid-term bank are occupied (counted from the last reset of any lane).
            return self._frames_seen - self._fill_origin >= self.cfg.num_slots - 1
        # Anchors fill when the data says so: read the empty count (one sync per eager warm-up frame).
        return int(self._empty_slots()) <= self.cfg.batch_size

    def _pool_full_after_replay(self) -> bool:
        if self.cfg.num_anchors == 0:
            return self._pool_full()
        # Full when every stream's only empty slot is the one its next frame is written to.
        empty = self._fill_probe.poll(self._empty_slots())
        return empty is not None and empty <= self.cfg.batch_size

    def _fill_level_changed(self) -> None:
        self._fill_probe.forget()

    def _empty_slots(self) -> torch.Tensor:
        """Empty slots of every stream together (every layer fills the same slots), a device scalar."""
        return (self._state.slot_tier[0] == _EMPTY).sum()

    def _refresh_mask(self) -> None:
        B, P, N = self.cfg.batch_size, self.cfg.num_slots, self.cfg.tokens_per_frame
        self._mask.view(B, P, N).copy_(self.slot_occupied(0)[:, :, None].expand(B, P, N))

    # ------------------------------------------------------------------ inspection
    @property
    def selection_state(self) -> SelectionState:
        """The selection state of every layer and stream (live tensors: read them, do not write them)."""
        return self._state

    def slot_frames(self, layer_idx: int) -> torch.Tensor:
        """Stream index of the frame in each slot of one layer (a live view: do not write).

        Returns
        -------
        LongTensor[B, P]
            -1 for an empty slot. After ``end_frame`` the slot the next frame goes to reads -1.
        """
        self._check_layer(layer_idx)
        return self._state.slot_frame[layer_idx]

    def slot_tiers(self, layer_idx: int) -> torch.Tensor:
        """:class:`fvkv._spec.Tier` code of each slot of one layer (a live view: do not write).

        Returns
        -------
        Int8Tensor[B, P]
        """
        self._check_layer(layer_idx)
        return self._state.slot_tier[layer_idx]

    def write_slots(self, layer_idx: int) -> torch.Tensor:
        """The slot of each stream that the next ``update`` of layer ``layer_idx`` writes (a live view: do not write).

        Returns
        -------
        LongTensor[B]
            Between ``update`` and ``end_frame``: the slot the current frame was written to.
        """
        self._check_layer(layer_idx)
        return self._state.write_slot[layer_idx]

    def slot_occupied(self, layer_idx: int) -> torch.Tensor:
        """Slots of one layer that attention may look at: retained frames and the current/next frame's slot.

        Returns
        -------
        BoolTensor[B, P]
            A new tensor (computed on the device, no host sync); what :meth:`attn_mask` is built from.
        """
        self._check_layer(layer_idx)
        state = self._state
        return (state.slot_tier[layer_idx] != _EMPTY) | (self._slot_ids == state.write_slot[layer_idx][:, None])

    def token_frames(self, layer_idx: int) -> torch.Tensor:
        """Frame index of every key token of one layer's pool view (the ``T = P*N`` keys ``update`` returns).

        Returns
        -------
        LongTensor[B, 1, T]
            A new tensor: each slot's :meth:`slot_frames` entry repeated N times, -1 for empty slots (one
            selection shared by all heads, hence the 1, as ``TokenKVCache.token_frames`` without per-head
            selection).
        """
        frames = self.slot_frames(layer_idx)
        B, P, N = self.cfg.batch_size, self.cfg.num_slots, self.cfg.tokens_per_frame
        return frames[:, None, :, None].expand(B, 1, P, N).reshape(B, 1, P * N)

    def frame_ids(self, layer_idx: int) -> torch.Tensor:
        """Stream indices of the frames layer ``layer_idx`` retains (sorted; a host sync).

        Returns
        -------
        LongTensor[B, n]
            n = the largest count over streams; streams that retain fewer are padded with -1 at the end.
        """
        return self._sorted_ids(self.slot_frames(layer_idx))

    def tiers(self, layer_idx: int) -> dict[str, torch.Tensor]:
        """Frames of each tier of one layer: ``{"first", "anchors", "mid"}`` -> list of LongTensor per stream."""
        frames, tiers = self.slot_frames(layer_idx).cpu(), self.slot_tiers(layer_idx).cpu()
        out = {}
        for name, code in (("first", _FIRST), ("anchors", _ANCHOR), ("mid", _MID)):
            out[name] = [frames[b][tiers[b] == code].sort().values for b in range(self.cfg.batch_size)]
        return out

    # ------------------------------------------------------------------ state
    def _state_tensors(self) -> dict[str, torch.Tensor]:
        tensors = {"k_pool": self._k_pool, "v_pool": self._v_pool, **self._state.tensors()}
        tensors.update(self._anchors.tensors())
        return tensors

    def _held_entries(self, tensors: dict[str, torch.Tensor], updated: list[bool]) -> torch.Tensor:
        # slot_tier [L, B, P] and write_slot [L, B] against the pool [L, B, H, P, N, D]
        tiers = tensors["slot_tier"]
        slots = torch.arange(tiers.shape[-1], device=tiers.device)
        written = torch.tensor(updated, dtype=torch.bool, device=tiers.device)[:, None, None]
        current = (slots == tensors["write_slot"][..., None]) & written
        return ((tiers != _EMPTY) | current)[:, :, None, :, None, None]

    def _check_state_values(self, tensors: dict[str, torch.Tensor], frames_seen: int, full: bool) -> None:
        cfg = self.cfg
        B, P = cfg.batch_size, cfg.num_slots
        self._require_step(tensors, "step", frames_seen)
        self._require_range(tensors, "slot_tier", 0, len(Tier), "Tier codes")
        self._require_range(tensors, "slot_frame", -1, max(frames_seen, 1), "frame indices (-1: empty)")
        if not torch.equal(tensors["slot_frame"] < 0, tensors["slot_tier"] == _EMPTY):
            raise ValueError("state_dict['slot_frame'] and state_dict['slot_tier'] disagree on which slots are empty")
        self._require_range(tensors, "write_slot", 0, P, "slot indices")
        self._require_finite(tensors, "proto", "dist", "anchor_signature", "anchor_conf_window", "anchor_sharp_window")
        self._require_range(tensors, "anchor_frame", -1, max(frames_seen, 1), "frame indices (-1: none)")
        self._require_range(tensors, "anchor_last", 0, max(frames_seen, 1), "frame indices")
        self._require_range(tensors, "anchor_stats_seen", 0, frames_seen + 1, "frame counts")
        self._check_slot_tables(tensors)
        self._check_anchor_tables(tensors)
        # Full exactly when the last end_frame left one empty slot per stream (the write slot), with or
        # without anchors (the fill level _pool_full reads, or the frame count it follows from).
        filled = int((tensors["slot_tier"][0] == _EMPTY).sum()) <= B
        if full != filled and not self._lane_was_reset(full, filled, tensors, frames_seen):
            raise ValueError(
                f"state_dict['full'] ({full}) disagrees with the slot tables, which say the pool is "
                f"{'' if filled else 'not '}full"
            )

    def _check_slot_tables(self, tensors: dict[str, torch.Tensor]) -> None:
        """The slot tables describe a stream this cache could have made (their ranges are checked already).

        Per layer and lane: every frame below the lane's own counter and held once; the first frame (with
        ``keep_first``) in the one first-frame slot, which every lane past its frame 0 has; no more mid-term
        frames than ``mid_capacity`` nor anchors than ``num_anchors``; and the write slot empty (the next frame,
        or the open frame's layers already written, go there: a slot that holds a frame would lose it).
        """
        cfg = self.cfg
        frames, tiers, write = tensors["slot_frame"], tensors["slot_tier"], tensors["write_slot"]
        step = tensors["step"]

        def where(mask: torch.Tensor) -> str:
            l, b, *rest = (int(i) for i in mask.nonzero()[0])
            return f"layer {l}, lane {b}" + (f", slot {rest[0]}" if rest else "")

        ahead = frames >= step[None, :, None]
        if bool(ahead.any()):
            raise ValueError(
                f"state_dict['slot_frame'] holds a frame its lane has not seen yet ({where(ahead)}: frame "
                f"{int(frames[ahead][0])}, lane counter state_dict['step'] = {step.tolist()})"
            )
        ordered = frames.sort(dim=-1).values
        twice = (ordered[..., 1:] == ordered[..., :-1]) & (ordered[..., 1:] >= 0)
        if bool(twice.any()):
            l, b, _ = (int(i) for i in twice.nonzero()[0])
            frame = int(ordered[l, b, 1:][twice[l, b]][0])
            raise ValueError(f"state_dict['slot_frame'] holds frame {frame} twice in layer {l}, lane {b}")
        first = tiers == _FIRST
        if cfg.keep_first:
            wrong = (first & (frames != 0)) | (~first & (frames == 0))
            if bool(wrong.any()):
                raise ValueError(
                    f"state_dict['slot_tier'] and state_dict['slot_frame'] disagree on the first frame ({where(wrong)} "
                    "holds another frame in the first-frame tier, or frame 0 in another tier)"
                )
            lacking = first.sum(dim=-1) != (step > 0)[None, :]
            if bool(lacking.any()):
                raise ValueError(
                    f"state_dict['slot_tier'] must hold one first-frame slot in each lane past its frame 0 (and none "
                    f"before), {where(lacking)} holds {int(first.sum(dim=-1)[lacking][0])}"
                )
        elif bool(first.any()):
            raise ValueError(f"state_dict['slot_tier'] has a first-frame slot ({where(first)}) but keep_first=False")
        for code, cap, what in ((_MID, cfg.mid_capacity, "mid_capacity"), (_ANCHOR, cfg.num_anchors, "num_anchors")):
            over = (tiers == code).sum(dim=-1) > cap
            if bool(over.any()):
                raise ValueError(
                    f"state_dict['slot_tier'] holds more slots of a tier than {what}={cap} at {where(over)}"
                )
        taken = tiers.gather(-1, write[..., None])[..., 0] != _EMPTY
        if bool(taken.any()):
            l, b = (int(i) for i in taken.nonzero()[0])
            slot = int(write[l, b])
            raise ValueError(
                f"state_dict['write_slot'] of layer {l}, lane {b} is slot {slot}, which holds frame "
                f"{int(frames[l, b, slot])} ({Tier(int(tiers[l, b, slot])).name} tier): the next frame would "
                "overwrite it"
            )

    def _check_anchor_tables(self, tensors: dict[str, torch.Tensor]) -> None:
        """The anchor tier agrees with itself and with the slot tables (the same anchors in every layer)."""
        cfg = self.cfg
        frames, tiers, step = tensors["slot_frame"], tensors["slot_tier"], tensors["step"]
        entries = tensors["anchor_frame"]
        first, hist = entries[:, 0], entries[:, 1:]
        bad_first = (first != -1) & ((first != 0) | (not cfg.keep_first))
        if bool(bad_first.any()):
            raise ValueError(
                "state_dict['anchor_frame'][:, 0] is the first frame's entry: 0 or -1 (always -1 without keep_first), "
                f"got {first.tolist()}"
            )
        ahead = hist >= step[:, None]
        ordered = hist.sort(dim=-1).values
        twice = (ordered[:, 1:] == ordered[:, :-1]) & (ordered[:, 1:] >= 0)
        if bool(ahead.any()) or bool(twice.any()):
            raise ValueError(
                "state_dict['anchor_frame'] must hold distinct frames each lane has seen (below state_dict['step'] = "
                f"{step.tolist()}), got {hist.tolist()}"
            )
        is_anchor = tiers == _ANCHOR
        listed = (frames[..., None] == hist[None, :, None, :]).any(dim=-1)  # [L, B, P]
        count = (hist >= 0).sum(dim=-1)[None, :]
        if bool((is_anchor & ~listed).any()) or bool((is_anchor.sum(dim=-1) != count).any()):
            raise ValueError(
                "state_dict['slot_tier'] and state_dict['anchor_frame'] disagree on the anchors (the anchor tier's "
                "slots of every layer hold exactly the frames of anchor_frame[:, 1:])"
            )
        newest = hist.clamp_min(0).amax(dim=-1) if hist.shape[-1] else torch.zeros_like(step)
        if not torch.equal(tensors["anchor_last"], newest):
            raise ValueError(
                f"state_dict['anchor_last'] ({tensors['anchor_last'].tolist()}) must be each lane's newest anchor "
                f"(0 for none): {newest.tolist()} by state_dict['anchor_frame']"
            )
        seen = tensors["anchor_stats_seen"]
        if bool((seen > step).any()):
            raise ValueError(
                f"state_dict['anchor_stats_seen'] ({seen.tolist()}) counts more frames than its lanes saw "
                f"(state_dict['step'] = {step.tolist()})"
            )

    # ------------------------------------------------------------------ held lanes
    def _lane_state(self) -> dict[str, tuple[torch.Tensor, int]]:
        """Every state tensor but the K/V pools, with the dimension that indexes lanes (what a held lane keeps)."""
        lane_dims = {"step": 0}  # the selection tables are [L, B, ...]; the per-lane counter and anchor tier [B, ...]
        tensors = {**self._state.tensors(), **self._anchors.tensors()}
        selection = set(self._state.tensors())
        return {name: (t, lane_dims.get(name, 1 if name in selection else 0)) for name, t in tensors.items()}

    @contextlib.contextmanager
    def holding(self, lanes):
        """Frame steps run inside leave the lanes where ``lanes`` is True exactly as they were.

        For lanes whose stream has no frame ready at a batched step (a served session between two frames): the
        step still computes their row (on whatever image the caller puts there), and on exit their selection
        state, frame counter and anchor tier are put back with ``torch.where`` over the small state tensors
        (device work only, no host sync: it may sit around a CUDA-graph replay). What the held rows wrote into
        the K/V pool went to their write slot, which holds nothing retained (the write slot is always empty)
        and is overwritten in every layer by the lane's next real frame before anything attends to it; the
        camera head's cache writes the same slot. The other lanes step as usual.

        The host's bookkeeping stays conservative: the frame count advances (it counts batched steps), the
        fill level no longer counts the held steps (a held lane did not fill), and a pool that was not full
        before is not full after (the next step re-reads it).

        Parameters
        ----------
        lanes : BoolTensor[B] or sequence of int
            As :meth:`reset`'s ``lanes`` (a bool tensor on the cache's device: no host-to-device copy).

        Raises
        ------
        TypeError, ValueError
            Naming ``lanes``; nothing changes.
        RuntimeError
            Inside an open frame (some layer updated since the last ``end_frame``).
        """
        mask = self._lane_mask(lanes)
        if any(self._updated):
            raise RuntimeError(
                "holding() inside an open frame: the held lanes' frame is half written; call it between frames"
            )
        if mask is None:
            yield self
            return
        kept = self._lane_state()
        saved = {name: t.clone() for name, (t, _) in kept.items()}
        was_full, frames_before = self._full, self._frames_seen
        try:
            yield self
        finally:
            B = self.cfg.batch_size
            for name, (t, dim) in kept.items():
                shape = [1] * t.dim()
                shape[dim] = B
                t.copy_(torch.where(mask.view(shape), saved[name], t))
            # The held lanes did not advance: the host's fill count (a lower bound on every lane's) neither.
            self._fill_origin += self._frames_seen - frames_before
            self._full = was_full
            self._fill_level_changed()

    def _clear(self) -> None:
        self._k_pool.zero_()
        self._v_pool.zero_()
        self._state.clear()
        self._anchors.reset()
        self._mask.zero_()

    def _clear_lanes(self, lanes: torch.Tensor) -> None:
        # A reset lane's K/V are zeroed, as in a fresh pool: its slots are empty and masked, but SDPA's softmax
        # would still turn a masked NaN (or a key whose q @ k overflows) into NaN for the restarted stream.
        lane = lanes[None, :, None, None, None, None]
        self._k_pool.masked_fill_(lane, 0)
        self._v_pool.masked_fill_(lane, 0)
        self._state.clear_lanes(lanes)
        self._anchors.reset_lanes(lanes)

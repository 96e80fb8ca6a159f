"""The protocol shared by fvkv's caches: validation, frame bookkeeping and state, around a static pool.

A subclass owns the pool layout and the selection: ``_write`` stores one layer's new frame,
``_select`` runs at ``end_frame``, ``_refresh_mask`` describes which slots hold something while the
pool fills, ``_pool_full`` says when it is full, ``_state_tensors`` lists what a state dict holds and
``_clear`` empties it. Everything else (argument checks that leave the cache untouched, the
update-once-per-layer rule, state dicts, reset) is here, once.

The state tensors are private (``_k_pool``, ``_v_pool``, the subclass's selection tensors); what code outside
the cache may read is exposed through read-only accessors (the pools as :attr:`PooledKVCache.k_pool` and
:attr:`PooledKVCache.v_pool`, ``token_frames`` on both caches, the slot accessors of ``FrameKVCache``).
"""

from __future__ import annotations

import contextlib

import torch

from fvkv import _validate as check
from fvkv.anchors import validate_stats
from fvkv.backend import resolve_backend
from fvkv.config import FrameKVConfig, FrameStats


class PooledKVCache:
    """Base of :class:`fvkv.FrameKVCache` and :class:`fvkv.token_cache.TokenKVCache`."""

    def __init__(self, cfg: FrameKVConfig, device: torch.device | str = "cpu"):
        if not isinstance(cfg, FrameKVConfig):
            raise TypeError(f"cfg must be a FrameKVConfig, got {type(cfg).__name__}")
        check.device("device", device)  # before anything touches it: a clear error, not torch's assertion
        self.cfg = cfg
        self.backend = resolve_backend(cfg.backend, device, self._triton_unsupported(cfg))
        self._frames_seen = 0
        self._full = False
        # Host frame count at the last reset of any lane: the host's fill level counts from there (a lower
        # bound on every lane's own frame count, which the device keeps in the per-lane `step`).
        self._fill_origin = 0
        self._updated = [False] * cfg.num_layers
        # Subclasses allocate _k_pool, _v_pool, _k_views, _v_views, _mask and set self.device.

    # ------------------------------------------------------------------ container protocol
    def __len__(self) -> int:
        """Number of layers."""
        return self.cfg.num_layers

    def __iter__(self):
        """``(keys, values)`` views of every layer's pool."""
        return iter(zip(self._k_views, self._v_views))

    @property
    def k_pool(self) -> torch.Tensor:
        """The K pool of every layer (a live tensor: read it, do not write it).

        ``[L, B, H, P, N, D]`` for ``FrameKVCache`` (P frame slots of N tokens), ``[L, B, H, T, D]`` for
        ``TokenKVCache`` (T token slots). Layer ``l``'s ``update`` returns a view of ``k_pool[l]``.
        """
        return self._k_pool

    @property
    def v_pool(self) -> torch.Tensor:
        """The V pool, shaped as :attr:`k_pool` (a live tensor: read it, do not write it)."""
        return self._v_pool

    @property
    def frames_seen(self) -> int:
        """Frame steps ended since the last full :meth:`reset` (host count; a replayed CUDA graph advances only
        the device counters). Each lane's own frame index is the device tensor ``step`` [B], which a lane
        reset (``reset(lanes=...)``) restarts at 0 for that lane alone."""
        return self._frames_seen

    @property
    def is_full(self) -> bool:
        """Whether every slot holds something at the next ``update`` (then ``attn_mask()`` is None).

        Exact after ``end_frame``; after :meth:`replayed` with anchors it may turn True up to two frames
        (``FillProbe.MAX_LAG``) late (the fill level is read back without a sync), never early.
        """
        return self._full

    def replayed(self, frames: int = 1) -> None:
        """Advance the host-side bookkeeping after ``frames`` replays of a captured frame step.

        A CUDA graph replays the device work of ``update`` and ``end_frame`` but not their Python
        bookkeeping; the device state (selections, counters) is already right. That bookkeeping is the
        frame count and, during warm-up, the fill level. Where the fill level follows from the frame count
        (no anchors) it is exact; where the data decides it (anchors) it is read back asynchronously, without
        a host sync, so :attr:`is_full` turns True up to two frames (``FillProbe.MAX_LAG``) after the pool
        filled. The warm-up program replayed meanwhile is exact over a full pool too (its mask then marks
        every slot).

        Raises ``TypeError``/``ValueError`` unless ``frames`` is an int >= 0, and ``RuntimeError`` inside an open
        frame (a replay runs whole frames: called now, it would drop the frame being written).
        """
        frames = check.integer("frames", frames, minimum=0)  # replays since the last call
        if any(self._updated):
            raise RuntimeError(
                "replayed() inside an open frame: some layer was updated since the last end_frame; "
                "call it after the replays, between frames"
            )
        for _ in range(frames):
            self._close_frame_on_host(replayed=True)

    @property
    def warmup_replayable(self) -> bool:
        """Whether a warm-up frame step (pool not yet full) may be captured and replayed as a CUDA graph.

        True for every fvkv cache: the warm-up program rebuilds its mask on the device from the slot tables
        at every frame, so one captured program is correct at any fill level and lane mix.
        """
        return True

    def nbytes(self) -> int:
        """Bytes of the preallocated K/V pools (constant for the stream)."""
        return self.k_pool.nbytes + self.v_pool.nbytes

    # ------------------------------------------------------------------ hot path
    def update(self, key_states: torch.Tensor, value_states: torch.Tensor, layer_idx: int):
        """Store frame t's keys and values of one layer; return the layer's whole K/V.

        Parameters
        ----------
        key_states, value_states : Tensor[B, H, N, D]
            The new frame's (post-norm, post-RoPE) keys and its values, in ``cfg.dtype``. Inputs that require
            grad are detached on write: the cache stores values and never joins autograd (the pool, and so
            the K/V returned, have no ``grad_fn``, and no frame's graph is kept alive by the stream). Gradients
            do not flow into the history through the cache; a caller that needs the current frame's gradient
            attends to it separately.
        layer_idx : int
            In ``[0, num_layers)``; each layer once per frame.

        Returns
        -------
        keys, values : Tensor[B, H, T, D]
            Views of the layer's pool (T fixed for the stream): everything retained exactly once plus
            this frame. Slots that hold nothing yet are masked by :meth:`attn_mask`.
        """
        self._check_update(key_states, value_states, layer_idx)
        if self._check_finite_now():
            for name, value in (("key_states", key_states), ("value_states", value_states)):
                if not bool(torch.isfinite(value).all()):
                    raise ValueError(f"{name} of layer {layer_idx} contains NaN or inf")
        key_states, value_states = key_states.detach(), value_states.detach()
        if not self._full and not any(self._updated):
            self._refresh_mask()
        self._write(layer_idx, key_states, value_states)
        self._updated[layer_idx] = True
        return self._k_views[layer_idx], self._v_views[layer_idx]

    def attn_mask(self) -> torch.Tensor | None:
        """Mask for the K/V the last ``update`` returned: None once every slot holds something.

        Returns
        -------
        None or BoolTensor[B, 1, 1, T] (token mode with per-head selection: [B, H, 1, T])
            True where attention may look (an SDPA boolean mask).
        """
        return None if self._full else self._mask

    def end_frame(self, stats: FrameStats | None = None) -> None:
        """Close frame t for every layer and free what the policy evicts.

        Parameters
        ----------
        stats : FrameStats or None
            What the anchor tier needs about this frame (None: not eligible for promotion). Checked before
            anything changes: its types and shapes always, its values for NaN/inf where ``check_finite``
            checks keys (then ``nonfinite_stats="raise"`` raises a ``ValueError`` naming the field); where
            the host does not look, the tier drops a non-finite stream's statistics on the device (see
            :class:`fvkv.FrameKVConfig`). Statistics that require grad are detached.
        """
        missing = [l for l, done in enumerate(self._updated) if not done]
        if missing:
            raise RuntimeError(f"end_frame called before update of layers {missing} for frame {self._frames_seen}")
        if stats is not None:
            validate_stats(stats, self.cfg.batch_size, self.device, finite=self._check_stats_now())
        self._select(stats)
        self._close_frame_on_host()

    def restart_frame(self) -> None:
        """Start the current frame over: every layer may be updated again before ``end_frame``.

        The frame keeps its slots, so a layer updated again overwrites what its earlier update of this frame
        wrote there; retained frames, the selection state and the frame count are untouched. For a caller
        that recomputes a frame (or times ``update`` of one layer repeatedly). Host-only: no device work.
        """
        self._updated = [False] * self.cfg.num_layers

    def _close_frame_on_host(self, *, replayed: bool = False) -> None:
        """The host-side part of closing a frame: end_frame's bookkeeping, and all a graph replay lacks."""
        self._frames_seen += 1
        self._updated = [False] * self.cfg.num_layers
        if self._full or _capturing(self.device):
            # A capture records a rehearsed step whose host state is restored afterwards, and cannot read the
            # fill level back; replays book it through replayed().
            return
        self._full = self._pool_full_after_replay() if replayed else self._pool_full()

    # ------------------------------------------------------------------ subclass hooks
    @staticmethod
    def _triton_unsupported(cfg: FrameKVConfig) -> str | None:
        """Why this cache's Triton path cannot take ``cfg`` (None: it can); ``"auto"`` then runs torch."""
        return None

    def _write(self, layer_idx: int, key_states: torch.Tensor, value_states: torch.Tensor) -> None:
        raise NotImplementedError

    def _select(self, stats: FrameStats | None) -> None:
        raise NotImplementedError

    def _refresh_mask(self) -> None:
        raise NotImplementedError

    def _pool_full(self) -> bool:
        raise NotImplementedError

    def _pool_full_after_replay(self) -> bool:
        """:meth:`_pool_full` without a host sync: False until the device's answer has arrived."""
        return self._pool_full()

    def _fill_level_changed(self) -> None:
        """Called when a reset or a load changes the fill level: forget what earlier frames said about it."""

    def _state_tensors(self) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def _clear(self) -> None:
        raise NotImplementedError

    def _clear_lanes(self, lanes: torch.Tensor) -> None:
        raise NotImplementedError

    # ------------------------------------------------------------------ validation
    def _check_update(self, key_states, value_states, layer_idx) -> None:
        cfg = self.cfg
        self._check_layer(layer_idx)
        expected = [cfg.batch_size, cfg.num_heads, cfg.tokens_per_frame, cfg.head_dim]
        for name, value in (("key_states", key_states), ("value_states", value_states)):
            check.tensor(name, value, ndim=4, dtypes=(cfg.dtype,), device=self.device)
            check.shape(name, value, expected)
        if self._updated[layer_idx]:
            raise RuntimeError(
                f"update called twice for layer {layer_idx} in frame {self._frames_seen}; call end_frame() first"
            )

    def _check_layer(self, layer_idx) -> None:
        check.integer("layer_idx", layer_idx, below=self.cfg.num_layers)

    def _check_finite_now(self) -> bool:
        if _capturing(self.device):
            return False  # a graph cannot read a flag back; the eager frames before capture were checked
        mode = self.cfg.check_finite
        if mode == "auto":
            return self.device.type == "cpu" or not self._full
        return mode == "always"

    def _check_stats_now(self) -> bool:
        """Whether ``end_frame`` checks its ``FrameStats`` for NaN/inf on the host (where keys are checked)."""
        return self.cfg.nonfinite_stats == "raise" and self._check_finite_now()

    @staticmethod
    def _sorted_ids(frames: torch.Tensor) -> torch.Tensor:
        """Distinct non-negative ids of each row [B, ...] sorted, -1 padded to the longest row (a host sync)."""
        frames = frames.flatten(1)
        big = torch.iinfo(torch.long).max
        ordered = torch.where(frames >= 0, frames, big).sort(dim=1).values
        distinct = torch.cat(
            [torch.ones_like(ordered[:, :1], dtype=torch.bool), ordered[:, 1:] != ordered[:, :-1]], dim=1
        ) & (ordered != big)
        n = int(distinct.sum(dim=1).max())
        rows = [ordered[b][distinct[b]] for b in range(frames.shape[0])]
        out = torch.full((frames.shape[0], n), -1, dtype=torch.long, device=frames.device)
        for b, row in enumerate(rows):
            out[b, : len(row)] = row
        return out

    # ------------------------------------------------------------------ state
    def reset(self, lanes=None) -> None:
        """Start a new stream in every lane, or in some lanes only (the pool is kept, not reallocated).

        Parameters
        ----------
        lanes : None, BoolTensor[B] or sequence of int
            None: everything empty, counters at zero (a new stream in every lane). Otherwise the lanes
            (batch rows) to restart, as a bool tensor on the cache's device (True: restart) or lane indices
            (converted to such a tensor once). Those lanes' slot tables, tiers, write slots, prototypes,
            distances, anchor tier and frame counter go back to a new stream's, on the device without a host
            sync for a bool tensor; the other lanes are untouched. A lane reset is not captured in a CUDA
            graph (a replay would clear the lanes without the host's switch to the masked program): it is
            refused while capturing.
            Their K/V are zeroed too, as in a fresh pool: their slots are empty and masked, but SDPA's softmax
            would still turn a masked NaN (stored with ``check_finite="never"``) into NaN. The host's
            ``frames_seen`` keeps counting frame steps; the pool is no longer full for the host (the masked
            program runs) until the reset lanes fill again.

        Raises
        ------
        TypeError, ValueError
            Naming ``lanes`` (wrong type, dtype, shape or device, an index out of range); nothing changes.
        RuntimeError
            A lane reset inside an open frame (some layer updated since the last ``end_frame``), or while a
            CUDA graph is being captured.
        """
        if lanes is None:
            self._clear()
            self._frames_seen = 0
            self._full = False
            self._fill_origin = 0
            self._updated = [False] * self.cfg.num_layers
            self._fill_level_changed()
            return
        if _capturing(self.device):
            raise RuntimeError(
                "reset(lanes=...) during CUDA-graph capture: a replay would clear the lanes on the device while "
                "the host still runs the full-pool program; reset lanes between replays, eagerly"
            )
        mask = self._lane_mask(lanes)
        if any(self._updated):
            raise RuntimeError(
                "reset(lanes=...) inside an open frame: the other lanes' frame is half written; "
                "call it between frames (after end_frame)"
            )
        if mask is None:  # an empty list of lanes: nothing to restart
            return
        self._clear_lanes(mask)
        self._full = False
        self._fill_origin = self._frames_seen
        self._fill_level_changed()
        self._refresh_mask()

    def _lane_mask(self, lanes) -> torch.Tensor | None:
        """``lanes`` as a BoolTensor[B] on the cache's device (None for an empty index list), checked."""
        B = self.cfg.batch_size
        if isinstance(lanes, torch.Tensor):
            if lanes.dtype != torch.bool:
                raise TypeError(
                    f"lanes must be a bool tensor of shape [{B}] (True: restart the lane) or a sequence of lane "
                    f"indices, got a {lanes.dtype} tensor"
                )
            if list(lanes.shape) != [B]:
                raise ValueError(f"lanes must have shape [{B}] (one flag per lane), got {list(lanes.shape)}")
            if lanes.device != self.device:
                raise ValueError(f"lanes must be on the cache's device {self.device}, got {lanes.device}")
            return lanes
        if isinstance(lanes, (str, bytes)) or not hasattr(lanes, "__iter__"):
            raise TypeError(
                f"lanes must be None, a bool tensor of shape [{B}] or a sequence of lane indices, "
                f"got {type(lanes).__name__}"
            )
        indices = list(lanes)
        for i in indices:
            check.integer("each lane index in lanes", i, below=B)
        if not indices:
            return None
        mask = torch.zeros(B, dtype=torch.bool)
        mask[torch.tensor([int(i) for i in indices], dtype=torch.long)] = True
        return mask.to(self.device)

    def state_dict(self) -> dict:
        """A snapshot (copies, not references) of the whole stream state.

        Returns
        -------
        dict
            ``config`` (plain fields), ``frames_seen``, ``full``, ``updated`` (layers already
            updated in the current frame) and every state tensor.
        """
        if not self._full and not _capturing(self.device):
            # After replays with anchors the host's flag may lag the device by up to two frames: settle it, so
            # that the snapshot's flag agrees with its slot tables (a read-back; state dicts are off the hot path).
            self._full = self._pool_full()
        sd = {
            "config": self.cfg.to_dict(),
            "frames_seen": self._frames_seen,
            "full": self._full,
            "updated": list(self._updated),
        }
        tensors = {name: t.detach().clone() for name, t in self._state_tensors().items()}
        # K/V that nothing holds (empty slots: a reset lane's or an evicted frame's old entries) are exported as
        # zeros, as load_state_dict stores them: the snapshot is canonical, whatever the pool's dead entries held.
        held = self._held_entries(tensors, self._updated)
        for name in ("k_pool", "v_pool"):
            tensors[name].masked_fill_(~held, 0)
        sd.update(tensors)
        return sd

    #: Configuration fields that are host-side policy, not stream state: a state made under one value loads
    #: under another.
    _HOST_POLICY_FIELDS = ("backend", "check_finite", "nonfinite_stats")

    def load_state_dict(self, state_dict: dict) -> None:
        """Resume a stream from :meth:`state_dict` (copied in place: views and graphs stay valid).

        The whole dict is validated before anything is copied (the configuration, every host field's type
        and range, every tensor's shape, dtype and layout, and the values' consistency: counters, slot
        codes, indices, the slot tables against each other and each lane's own frame counter, NaN/inf in
        every float field and in the K/V the stream holds), so a load that raises leaves the cache exactly as
        it was. K/V entries the stream does not hold (empty slots) are stored as zeros, as in a fresh pool,
        whatever the dict holds there: the loaded stream attends exactly as a fresh one would. The attention
        mask is rebuilt from the loaded state, so a stream snapshotted between two updates of a frame goes on
        exactly. A snapshot taken between CUDA-graph replays without :meth:`replayed` (host and device
        frame counters apart) is refused.

        Raises
        ------
        TypeError, ValueError
            Naming the key that is missing, malformed or inconsistent.
        """
        tensors, host = self._validated_state(state_dict)
        # Entries nothing holds are stored as zeros, as in a fresh pool: attention masks them, but a masked NaN
        # (or a key so large that q @ k overflows) still poisons SDPA's softmax (-inf + NaN is NaN).
        held = self._held_entries(tensors, host[2])
        for name, target in self._state_tensors().items():
            if name in ("k_pool", "v_pool"):
                target.copy_(tensors[name].masked_fill(~held, 0))
            else:
                target.copy_(tensors[name])
        self._frames_seen, self._full, self._updated = host
        # The host's fill level counts from the most recent lane reset: the youngest lane's frame count.
        self._fill_origin = self._frames_seen - int(tensors["step"].min())
        self._fill_level_changed()
        self._refresh_mask()

    def _validated_state(self, state_dict) -> tuple[dict[str, torch.Tensor], tuple[int, bool, list[bool]]]:
        """Check a whole state dict against this cache; return its tensors (detached) and host fields."""
        me = type(self).__name__
        if not isinstance(state_dict, dict):
            raise TypeError(f"state_dict must be a dict made by {me}.state_dict(), got {type(state_dict).__name__}")
        targets = self._state_tensors()
        expected = {"config", "frames_seen", "full", "updated", *targets}
        missing = [k for k in ("config", "frames_seen", "full", "updated", *targets) if k not in state_dict]
        if missing:
            raise ValueError(f"state_dict lacks {missing} (not a complete {me}.state_dict())")
        unexpected = sorted(str(k) for k in state_dict if k not in expected)
        if unexpected:
            raise ValueError(f"state_dict has unexpected keys {unexpected} (not made by {me}.state_dict())")

        config = state_dict["config"]
        if not isinstance(config, dict):
            raise TypeError(
                f"state_dict['config'] must be a dict (FrameKVConfig.to_dict()), got {type(config).__name__}"
            )
        mine = {k: v for k, v in self.cfg.to_dict().items() if k not in self._HOST_POLICY_FIELDS}
        theirs = {k: v for k, v in config.items() if k not in self._HOST_POLICY_FIELDS}
        if mine != theirs:
            diff = sorted(str(k) for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
            raise ValueError(f"state_dict was made with another configuration (differs in {diff})")

        frames_seen = state_dict["frames_seen"]
        check.integer("state_dict['frames_seen']", frames_seen, minimum=0)
        full = state_dict["full"]
        if not isinstance(full, bool):
            raise TypeError(f"state_dict['full'] must be a bool, got {type(full).__name__}")
        updated = state_dict["updated"]
        L = self.cfg.num_layers
        if not isinstance(updated, (list, tuple)) or len(updated) != L or not all(isinstance(u, bool) for u in updated):
            got = f"{len(updated)} items" if isinstance(updated, (list, tuple)) else type(updated).__name__
            raise ValueError(
                f"state_dict['updated'] must be a list of {L} bools (layers updated in the current frame), got {got}"
            )

        tensors = {}
        for name, target in targets.items():
            value = state_dict[name]
            want = f"a {target.dtype} tensor of shape {list(target.shape)}"
            if not isinstance(value, torch.Tensor):
                raise TypeError(f"state_dict[{name!r}] must be {want}, got {type(value).__name__}")
            if name == "step" and value.dim() == 0:
                raise ValueError(
                    f"state_dict['step'] must be {want} (one frame counter per lane), got a scalar: a state "
                    "dict made before per-lane frame counters cannot be loaded"
                )
            if value.shape != target.shape or value.dtype != target.dtype:
                raise ValueError(
                    f"state_dict[{name!r}] must be {want}, got a {value.dtype} tensor of shape {list(value.shape)}"
                )
            if value.layout != torch.strided or value.device.type == "meta":
                raise ValueError(
                    f"state_dict[{name!r}] must be a dense tensor with data, got layout {value.layout} "
                    f"on {value.device}"
                )
            tensors[name] = value.detach()
        self._check_state_values(tensors, int(frames_seen), full)
        self._require_finite_where_held(tensors, list(updated))
        return tensors, (int(frames_seen), full, list(updated))

    def _check_state_values(self, tensors: dict[str, torch.Tensor], frames_seen: int, full: bool) -> None:
        """Subclass hook: raise ``ValueError`` naming the key when loaded values contradict each other."""

    def _held_entries(self, tensors: dict[str, torch.Tensor], updated: list[bool]) -> torch.Tensor:
        """Subclass hook: a bool mask, broadcastable to ``tensors["k_pool"]``, of the entries the stream holds: its
        retained frames or tokens, and the current frame's, written to the write slots of the ``updated`` layers
        (what attention reads). Everything else (empty slots, a reset lane's old K/V) is never read."""
        raise NotImplementedError

    def _require_finite_where_held(self, tensors: dict[str, torch.Tensor], updated: list[bool]) -> None:
        """What ``update`` refuses to store is refused here too, where it is held (a host sync: state loads are not
        on the hot path)."""
        held = self._held_entries(tensors, updated)
        for name in ("k_pool", "v_pool"):
            if bool((~torch.isfinite(tensors[name]) & held).any()):
                raise ValueError(
                    f"state_dict[{name!r}] holds NaN or inf in a retained slot (keys stored with "
                    "check_finite='never', or unchecked on CUDA): the stream it resumes is corrupt"
                )

    @staticmethod
    def _require_range(tensors: dict[str, torch.Tensor], name: str, low: int, high: int, what: str) -> None:
        """Every value of ``tensors[name]`` in ``[low, high)`` (a host sync: state loads are not on the hot path)."""
        t = tensors[name]
        if t.numel() and not (int(t.min()) >= low and int(t.max()) < high):
            raise ValueError(
                f"state_dict[{name!r}] must hold {what} in [{low}, {high}), got values in "
                f"[{int(t.min())}, {int(t.max())}]"
            )

    @staticmethod
    def _require_finite(tensors: dict[str, torch.Tensor], *names: str) -> None:
        for name in names:
            if not bool(torch.isfinite(tensors[name]).all()):
                raise ValueError(
                    f"state_dict[{name!r}] contains NaN or inf (a stream fed non-finite keys with "
                    "check_finite='never' cannot be resumed)"
                )

    @staticmethod
    def _require_step(tensors: dict[str, torch.Tensor], name: str, frames_seen: int) -> None:
        """Each lane's frame counter within the host's count (equal to it unless the lane was reset since)."""
        step = tensors[name]
        if int(step.max()) > frames_seen or int(step.min()) < 0:
            raise ValueError(
                f"state_dict['frames_seen'] ({frames_seen}) disagrees with the device frame counters "
                f"state_dict[{name!r}] ({step.tolist()}), which must be in [0, frames_seen]; after CUDA-graph "
                "replays call replayed() before state_dict()"
            )

    @staticmethod
    def _lane_was_reset(full: bool, filled: bool, tensors: dict[str, torch.Tensor], frames_seen: int) -> bool:
        """Whether a ``full=False`` over a filled pool is the host's conservative flag after a lane reset."""
        return not full and filled and int(tensors["step"].min()) < frames_seen

    @contextlib.contextmanager
    def rehearsal(self, *, full: bool | None = None):
        """Frame steps run inside are undone on exit: to run a phase's kernels once, or capture it, ahead.

        Everything the steps change is restored (selection state, counters, mask, host bookkeeping)
        except the K/V they wrote, and those went to the slots the next real frame writes first: a
        frame is always written to a slot that holds nothing retained. The stream then goes on as if
        the rehearsed steps had not happened.

        Parameters
        ----------
        full : bool, optional
            Run the steps as if the pool were full (True: the steady program, attending to every slot
            without a mask) or filling (False); None keeps the current phase.

        Raises
        ------
        RuntimeError
            Inside an open frame (some layer updated since the last ``end_frame``).
        """
        if any(self._updated):
            raise RuntimeError(
                "rehearsal() inside an open frame: the rehearsed steps would overwrite the K/V "
                "this frame has written; call it between frames (after end_frame)"
            )
        kept = {name: t for name, t in self._state_tensors().items() if name not in ("k_pool", "v_pool")}
        kept["_mask"] = self._mask
        saved = {name: t.clone() for name, t in kept.items()}
        host = self._host_bookkeeping()
        if full is not None:
            self._full = full
        try:
            yield self
        finally:
            for name, t in kept.items():
                t.copy_(saved[name])
            self._restore_host_bookkeeping(host)

    def _host_bookkeeping(self) -> tuple:
        """The host-side stream state (frame count, fill flag, updated layers), for :meth:`_restore_host_bookkeeping`.

        A CUDA-graph capture runs a step's Python without its kernels: a caller that captures a step at a real
        frame saves this first and restores it after, then books the replay with :meth:`replayed`.
        """
        return (self._frames_seen, self._full, list(self._updated), self._fill_origin)

    def _restore_host_bookkeeping(self, saved: tuple) -> None:
        self._frames_seen, self._full, updated, self._fill_origin = saved
        self._updated = list(updated)


def _capturing(device: torch.device) -> bool:
    """Whether the current CUDA stream is capturing a graph (then nothing may be read back)."""
    return device.type == "cuda" and torch.cuda.is_available() and torch.cuda.is_current_stream_capturing()

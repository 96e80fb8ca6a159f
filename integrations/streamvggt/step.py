"""The adapter-owned frame step of a patched StreamVGGT: aggregator, camera head, heads, ``end_frame``.

``Aggregator.forward`` builds its position tensors on the CPU and copies them to the GPU on every call,
and StreamVGGT's RoPE reads ``int(positions.max())`` back from the device at every attention, so a frame
step that goes through them can neither run free of host syncs nor be captured in a CUDA graph. The step
here calls the model's own submodules in the aggregator's order (frame block, then global block, per
depth), with positions computed once on the device and a RoPE whose table size is read once, so that in
steady state a whole frame is one graph replay. Its outputs equal ``model.aggregator`` (patched) and the
heads called the usual way; ``tests/test_streamvggt_adapter.py`` checks it.
"""

from __future__ import annotations

import contextlib
import warnings

import torch

from fvkv.config import FrameStats
from fvkv.integrations.streamvggt.blocks import CastWeights, Compiled, StepBlocks, embed_tokens, needed_depths
from fvkv.integrations.streamvggt.patch import StreamVGGTHandle


class FrameStep:
    """One streaming step of a patched StreamVGGT for frames of a fixed size.

    Parameters
    ----------
    model : StreamVGGT (patched)
    handle : StreamVGGTHandle
    image_shape : (B, 3, H, W)
    device : torch.device
    amp_dtype : torch.dtype or None
        Autocast dtype of the aggregator (None: no autocast); the heads run in fp32 as in StreamVGGT.
    heads : set of str
        Which heads to run: ``"depth"``, ``"points"``.
    compile : bool
        Run the aggregator's blocks as ``torch.compile``'d segments (:mod:`fvkv.integrations.streamvggt.blocks`).
    heads_dtype : torch.dtype or None
        Autocast dtype of the depth and point heads (None: fp32, as StreamVGGT runs them); the camera head always
        runs in fp32.

    Attributes
    ----------
    blocks : StepBlocks or None
        The segmented blocks (None for an aggregator laid out otherwise: its blocks run as the model's own).
    part : callable or None
        ``part(name)`` -> context manager around each part of the frame (``"embed"``, ``"frame_blocks"``,
        ``"global_blocks"``, ``"attention"``, ``"camera_head"``, ``"depth_head"``, ``"point_head"``,
        ``"end_frame"``): the benchmarks' per-part timing. None (default) runs the frame fused.
    """

    def __init__(
        self, model, handle: StreamVGGTHandle, image_shape, device, amp_dtype, heads, *, compile=False, heads_dtype=None
    ):
        agg = model.aggregator
        if (
            list(getattr(agg, "aa_order", ["frame", "global"])) != ["frame", "global"]
            or getattr(agg, "aa_block_size", 1) != 1
        ):
            raise ValueError(
                "the fvkv frame step supports the aggregator layout aa_order=['frame', 'global'], "
                "aa_block_size=1 (StreamVGGT's)"
            )
        self.model, self.handle, self.device, self.amp_dtype = model, handle, torch.device(device), amp_dtype
        self.heads = set(heads)
        # StreamVGGT makes these buffers with the legacy FloatTensor constructor, which ignores a default
        # device (a model built under `with torch.device("cuda")` keeps them on the CPU), and moves them to
        # the images' device at every call. One copy at set-up does the same without a per-frame transfer,
        # which a CUDA graph could not capture.
        self.resnet_mean = agg._resnet_mean.to(self.device, copy=True)
        self.resnet_std = agg._resnet_std.to(self.device, copy=True)
        B, _, H, W = image_shape
        self.image_hw = (H, W)
        self.pos = None
        if getattr(agg, "rope", None) is not None:
            grid = agg.position_getter(B, H // agg.patch_size, W // agg.patch_size, device=self.device) + 1
            special = torch.zeros(B, agg.patch_start_idx, 2, dtype=grid.dtype, device=self.device)
            self.pos = torch.cat([special, grid], dim=1)
            self._patch_rope(agg.rope, int(self.pos.max()) + 1)  # the one read-back, at set-up
        self._camera_past = [None] * len(model.camera_head.trunk)
        self._global_past = None
        self.part = None
        self.heads_dtype = heads_dtype
        self.blocks = None
        self._block_modules = [m for blocks in (agg.frame_blocks, agg.global_blocks) for m in blocks.modules()]
        try:
            q_dtype = _q_dtype(agg, self.device, amp_dtype)
            needed = needed_depths(model, agg.depth, self.heads)
            self.blocks = StepBlocks(agg, self.pos, q_dtype, compile=compile, needed=needed)
        except ValueError as err:
            if compile:
                warnings.warn(f"fvkv: {err}; its blocks run uncompiled", RuntimeWarning, stacklevel=2)
        # The aggregator's linear and convolution weights cast to the autocast dtype once (autocast would cast
        # them at every call); the heads' convolutions channels-last on CUDA (the same values, NHWC kernels).
        blocks = [agg.patch_embed, agg.frame_blocks, agg.global_blocks]
        self.aggregator_weights = CastWeights(blocks, dtype=amp_dtype) if amp_dtype is not None else None
        heads_layout = torch.channels_last if self.device.type == "cuda" else None
        heads = [getattr(model, name, None) for name in ("depth_head", "point_head")]
        self.depth_weights, self.point_weights = (
            CastWeights([] if head is None else [head], dtype=heads_dtype, memory_format=heads_layout) for head in heads
        )
        self._side_streams: list[torch.cuda.Stream] = []
        # The DPT heads as compiled functions (inductor fuses their pointwise and resampling work around the
        # convolutions); the autocast and the weight swap stay outside, as for the blocks.
        compile_heads = compile and COMPILE_HEADS
        self._dpt = {
            name: Compiled(_dpt_call(getattr(model, name)), compile_heads)
            for name in ("depth_head", "point_head")
            if getattr(model, name, None) is not None
        }

    def _patch_rope(self, rope, table_size: int) -> None:
        for name in ("_compute_frequency_components", "_apply_1d_rope"):
            if not hasattr(rope, name):
                raise ValueError(
                    f"the model's RoPE has no {name}(): the fvkv frame step cannot run it without a host sync"
                )
        static = self.pos

        def forward(self, tokens, positions):
            if positions is not static:
                return type(self).forward(self, tokens, positions)
            # StreamVGGT's RoPE with the table size known in advance instead of int(positions.max()) + 1.
            cos, sin = self._compute_frequency_components(tokens.size(-1) // 2, table_size, tokens.device, tokens.dtype)
            vertical, horizontal = tokens.chunk(2, dim=-1)
            vertical = self._apply_1d_rope(vertical, positions[..., 0], cos, sin)
            horizontal = self._apply_1d_rope(horizontal, positions[..., 1], cos, sin)
            return torch.cat((vertical, horizontal), dim=-1)

        # On the instance, recorded by the handle: revert_fvkv undoes it with the adapter's own patches, and a
        # later step of the same handle replaces it.
        self.handle.patch_method(rope, "forward", forward)

    def new_stream(self) -> None:
        self.handle.reset()
        self._camera_past = [None] * len(self.model.camera_head.trunk)
        self._global_past = None

    def resume(self, state: dict) -> None:
        """Continue the stream ``state`` (a :meth:`StreamVGGTHandle.state_dict`) holds: the next step is its frame
        ``state["frames"]``.

        Loads the handle's state (checked whole first: see :meth:`StreamVGGTHandle.load_state_dict`) and sets the
        pasts the step hands from frame to frame as a running stream has them: they say only that the stream has
        started (the patched attention reads the cache, not them), so they are the pools' views. Raises
        ``ValueError`` when the state's frames have another token count than this step's.
        """
        cache_state = state.get("cache") if isinstance(state, dict) else None
        if isinstance(cache_state, dict) and isinstance(cache_state.get("config"), dict):
            agg = self.model.aggregator
            H, W = self.image_hw
            tokens = agg.patch_start_idx + (H // agg.patch_size) * (W // agg.patch_size)
            theirs = cache_state["config"].get("tokens_per_frame")
            if theirs != tokens:
                raise ValueError(
                    f"the resumed state's frames have {theirs} tokens each; frames of {H}x{W} have {tokens}: "
                    "resume a stream with frames of the size it started with"
                )
        self.handle.load_state_dict(state)
        started = self.handle.cache is not None
        self._global_past = list(self.handle.cache)[-1] if started else None
        self._camera_past = [None] * len(self.model.camera_head.trunk)

    @contextlib.contextmanager
    def rehearsal(self, *, full: bool | None = None):
        """Steps run inside are undone on exit (see :meth:`StreamVGGTHandle.rehearsal`); ``full`` picks the phase.

        Besides the cache's state and the handle's frame bookkeeping this restores the step's own (the
        pasts handed from frame to frame); the camera cache rebuilds its masks at every frame and writes
        to the global cache's write slot. A stream that rehearses both phases after its first frame
        continues exactly as one that does not.

        Raises
        ------
        RuntimeError
            Before the stream's first frame, or while a frame is open.
        """
        saved = (self._global_past, list(self._camera_past))
        with self.handle.rehearsal(full=full):
            try:
                yield self
            finally:
                self._global_past, self._camera_past = saved

    def _special_tokens(self, agg, B: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The camera and register tokens of this frame, [B, 1, C] and [B, R, C]: each lane's first-frame
        entry where that lane is at its first frame, the others' entry elsewhere.

        At a stream's first frame every lane starts (``_global_past`` is None). After it, a lane restarted
        by ``cache.reset(lanes=...)`` is at its first frame again while the others are not, so the choice is
        made per lane on the device from the cache's per-lane frame counter (``step == 0``), which a captured
        graph reads live: one graph serves lanes of any age. A cache without per-lane counters (token
        retention) has no lane resets and keeps the others' entry.
        """
        if self._global_past is None:
            return agg.camera_token[:, 0].expand(B, -1, -1), agg.register_token[:, 0].expand(B, -1, -1)
        state = getattr(self.handle.cache, "selection_state", None)
        if state is None:
            return agg.camera_token[:, 1].expand(B, -1, -1), agg.register_token[:, 1].expand(B, -1, -1)
        first = (state.step == 0)[:, None, None]  # [B, 1, 1]: this lane's frame is its stream's first
        camera = torch.where(first, agg.camera_token[:, 0], agg.camera_token[:, 1])
        register = torch.where(first, agg.register_token[:, 0], agg.register_token[:, 1])
        return camera.expand(B, -1, -1), register.expand(B, -1, -1)

    def _hooked(self) -> bool:
        """Whether a forward hook sits on a block's module: the segmented step calls no block's forward, so the
        model's own blocks run instead (as a hook would see them)."""
        from torch.nn.modules import module as nn_module

        if nn_module._global_forward_hooks or nn_module._global_forward_pre_hooks:
            return True
        return any(m._forward_hooks or m._forward_pre_hooks for m in self._block_modules)

    def _part(self, name: str):
        return contextlib.nullcontext() if self.part is None else self.part(name)

    def _cached_attention(self, layer: int, q, k, v) -> torch.Tensor:
        out, kv = self.handle.cached_attention(layer, q, k, v, new_stream=layer == 0 and self._global_past is None)
        if layer == self.handle.num_layers - 1:
            self._global_past = kv
        return out

    def aggregate(self, images: torch.Tensor) -> tuple[list[torch.Tensor | None], int]:
        """images [B, 1, 3, H, W] -> (per-depth tokens [B, 1, P, 2C] or None where no head reads them,
        patch_start_idx)."""
        weights = contextlib.nullcontext() if self.aggregator_weights is None else self.aggregator_weights.swapped()
        with weights:
            if self.blocks is None or self._hooked():
                return self._aggregate_by_blocks(images)
            # Copied at every frame: the first frame's tokens are views of the parameters, the later ones computed
            # per lane; one layout (dense strides, no autograd flag) keeps the compiled embed to one graph.
            camera, register = (
                t.detach().clone(memory_format=torch.contiguous_format)
                for t in self._special_tokens(self.model.aggregator, images.shape[0])
            )
            outputs = self.blocks.run(
                images, self.resnet_mean, self.resnet_std, camera, register, self._cached_attention, self.part
            )
        return outputs, self.model.aggregator.patch_start_idx

    def _aggregate_by_blocks(self, images: torch.Tensor) -> tuple[list[torch.Tensor], int]:
        """:meth:`aggregate` through the model's own blocks (an aggregator the segmented step cannot run)."""
        agg = self.model.aggregator
        B, S = images.shape[:2]
        camera, register = self._special_tokens(agg, B)
        tokens = embed_tokens(agg.patch_embed, images, self.resnet_mean, self.resnet_std, camera, register)
        _, P, C = tokens.shape
        outputs = []
        past = self._global_past  # None at a stream's first frame: layer 0 then starts a new stream
        for i in range(agg.depth):
            tokens = agg.frame_blocks[i](tokens, pos=self.pos)
            frame_tokens = tokens
            tokens, kv = agg.global_blocks[i](tokens, pos=self.pos, past_key_values=past, use_cache=True)
            outputs.append(torch.cat([frame_tokens, tokens], dim=-1).reshape(B, S, P, 2 * C))
        self._global_past = kv
        return outputs, agg.patch_start_idx

    def __call__(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        """image [B, 3, H, W] -> every computed output of this frame; the frame is closed (end_frame)."""
        images = image[:, None]
        with torch.autocast(
            self.device.type,
            dtype=self.amp_dtype or torch.float32,
            enabled=self.amp_dtype is not None,
            cache_enabled=False,
        ):
            tokens, start = self.aggregate(images)
        out = self._run_heads(tokens, images, start)
        stats = None
        if "depth_conf" in out:
            stats = FrameStats(confidence=out["depth_conf"], image=image, pose_enc=out["pose_enc"])
        with self._part("end_frame"):
            self.handle.end_frame(stats)
        return out

    def _head_branches(self, tokens, images, start) -> list:
        """The heads of a frame as independent branches: ``(part, fn)``, ``fn() -> {output: tensor}``."""
        model = self.model
        heads_autocast = dict(dtype=self.heads_dtype or torch.float32, enabled=self.heads_dtype is not None)

        def camera():
            with torch.autocast(self.device.type, enabled=False):
                poses, self._camera_past = model.camera_head(
                    tokens, past_key_values_camera=self._camera_past, use_cache=True
                )
            return {"pose_enc": poses[-1][:, 0]}

        def depth():
            with torch.autocast(self.device.type, **heads_autocast, cache_enabled=False), self.depth_weights.swapped():
                value, conf = self._dpt["depth_head"](tokens, images, start)
            return {"depth": value[:, 0, ..., 0].float(), "depth_conf": conf[:, 0].float()}

        def points():
            with torch.autocast(self.device.type, **heads_autocast, cache_enabled=False), self.point_weights.swapped():
                value, conf = self._dpt["point_head"](tokens, images, start)
            return {"world_points": value[:, 0].float(), "world_points_conf": conf[:, 0].float()}

        branches = [("camera_head", camera)]
        if "depth" in self.heads:
            branches.append(("depth_head", depth))
        if "points" in self.heads:
            branches.append(("point_head", points))
        return branches

    def _run_heads(self, tokens, images, start) -> dict[str, torch.Tensor]:
        """The camera, depth and point heads of a frame; on CUDA each on a stream of its own, concurrently.

        The heads read the same tokens and nothing of each other, and none fills the GPU alone (the camera
        head's fp32 matrix-vector products are bound by weight reads, the DPT heads' convolutions by
        activations), so they overlap. The same kernels run as in sequence: the outputs are the same. Side
        streams fork from the current stream and join it before the frame closes, so a CUDA-graph capture records
        them as parallel branches. The benchmarks' per-part timing (``part``) runs them in sequence.
        """
        branches = self._head_branches(tokens, images, start)
        out: dict[str, torch.Tensor] = {}
        if self.device.type != "cuda" or self.part is not None or not HEADS_ON_SIDE_STREAMS:
            for name, fn in branches:
                with self._part(name):
                    out.update(fn())
            return out
        main = torch.cuda.current_stream(self.device)
        while len(self._side_streams) < len(branches) - 1:
            self._side_streams.append(torch.cuda.Stream(self.device))
        side = []
        for (_, fn), stream in zip(branches[1:], self._side_streams):
            stream.wait_stream(main)
            with torch.cuda.stream(stream):
                side.append((stream, fn()))
        out.update(branches[0][1]())
        capturing = torch.cuda.is_current_stream_capturing()
        for stream, result in side:
            main.wait_stream(stream)
            for tensor in result.values():
                if not capturing:  # made on the side stream, read on the main one (a replay's memory is static)
                    tensor.record_stream(main)
            out.update(result)
        return out


#: Whether the frame step runs its heads on CUDA streams of their own (see :meth:`FrameStep._run_heads`).
HEADS_ON_SIDE_STREAMS = True

#: Whether a compiled frame step (``compile=True``) compiles the DPT heads too, not only the aggregator's blocks.
#: Off until measured on a GPU: ``benchmarks/bench_frame.py --compile-heads`` times the heads both ways.
COMPILE_HEADS = False


def _dpt_call(head):
    """``head(tokens, images=..., patch_start_idx=...)`` with positional arguments (what ``Compiled`` calls)."""

    def call(tokens, images, start):
        return head(tokens, images=images, patch_start_idx=start)

    return call


def _q_dtype(agg, device: torch.device, amp_dtype: torch.dtype | None) -> torch.dtype:
    """The dtype of the global layers' queries after their q-norm under the step's autocast (what RoPE sees)."""
    attn = agg.global_blocks[0].attn
    probe = torch.zeros(1, 1, 1, attn.head_dim, device=device)
    with torch.autocast(device.type, dtype=amp_dtype or torch.float32, enabled=amp_dtype is not None):
        return attn.q_norm(probe.to(amp_dtype or torch.float32)).dtype

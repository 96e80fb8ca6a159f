"""The aggregator's 48 blocks as the frame step runs them: segments between the global attentions.

A StreamVGGT frame runs, per depth ``i``, frame block ``i`` (attention over the frame's own tokens) and global
block ``i`` (attention over the cache). Everything but the cached attention is dense, shape-static work, so the
step runs it as 25 *segments*, each ending at a global attention and starting after the previous one:

    segment 0:   patch tokens -> frame block 0 -> global block 0 up to q, k, v
    segment i:   global block i-1 after its attention -> frame block i -> global block i up to q, k, v
    segment 24:  global block 23 after its attention

Between two segments the step writes the new frame's keys into the cache and attends over the pool (fvkv's
kernels, outside any trace). With ``compile=True`` each segment is one ``torch.compile``'d function (inductor,
its default mode, without inductor's own CUDA graphs: the frame step captures the whole frame itself), shared
by every depth, since the blocks are arguments and their weights graph inputs: one compile per segment kind
and shape. Layer norms, RoPE, casts, layer scales and residuals then fuse into the matrix products' neighbours.

Two rewrites make a segment traceable and cheaper without changing a value:
- RoPE: positions are the same for every frame, so its ``cos``/``sin`` rows are gathered once at set-up
  (StreamVGGT gathers them at every call and reads ``int(positions.max())`` back from the device); the
  rotation is checked at set-up to equal the model's own RoPE bit for bit, else the step does not run.
- Weights: under autocast every linear and convolution casts its fp32 weight to the compute dtype at every
  call. :class:`CastWeights` holds those casts, made once, and swaps them in while the step runs (the same
  rounding, so the same values); the model's own parameters are put back after every step.

``tests/test_streamvggt_blocks.py`` checks the segments against the model's own blocks.
"""

from __future__ import annotations

import contextlib
import warnings

import torch
import torch.nn.functional as F

from fvkv.integrations.streamvggt.patch import finish_attention, new_frame_qkv


class CastWeights:
    """The weights of ``modules``' linear and convolution layers, cast once, swapped in while a step runs.

    Parameters
    ----------
    modules : iterable of torch.nn.Module
        Roots whose ``nn.Linear`` / ``nn.Conv2d`` descendants are cast (weight and bias).
    dtype : torch.dtype or None
        The cast's dtype (the autocast dtype); None keeps the dtype.
    memory_format : torch.memory_format or None
        ``torch.channels_last`` lays 4-d convolution weights out channels-last (the convolutions then run NHWC);
        None keeps the layout.

    Notes
    -----
    The swap replaces entries of the modules' ``_parameters`` and puts the originals back on exit, so the model
    a user holds between steps is exactly theirs. A CUDA graph captured inside reads the copies' memory, which
    lives as long as this object.
    """

    def __init__(self, modules, dtype: torch.dtype | None = None, memory_format: torch.memory_format | None = None):
        self._swaps: list[tuple[torch.nn.Module, str, torch.Tensor]] = []
        seen: set[int] = set()
        for root in modules:
            for module in root.modules():
                if id(module) in seen or not isinstance(module, (torch.nn.Linear, torch.nn.Conv2d)):
                    continue
                seen.add(id(module))
                for name, param in module.named_parameters(recurse=False):
                    cast = param.detach()
                    if dtype is not None and cast.is_floating_point() and cast.dtype != dtype:
                        cast = cast.to(dtype)
                    if memory_format is not None and cast.dim() == 4:
                        cast = cast.contiguous(memory_format=memory_format)
                    if cast.data_ptr() != param.data_ptr():  # a copy was made: swap it in
                        self._swaps.append((module, name, torch.nn.Parameter(cast, requires_grad=False)))

    def nbytes(self) -> int:
        """Bytes the copies take (beyond the model's own parameters)."""
        return sum(p.numel() * p.element_size() for _, _, p in self._swaps)

    @contextlib.contextmanager
    def swapped(self):
        """The cast weights in place of the model's while the block runs."""
        originals = [module._parameters[name] for module, name, _ in self._swaps]
        try:
            for module, name, cast in self._swaps:
                module._parameters[name] = cast
            yield self
        finally:
            for (module, name, _), original in zip(self._swaps, originals):
                module._parameters[name] = original


def rope_tables(rope, positions: torch.Tensor, head_dim: int, dtype: torch.dtype) -> tuple[torch.Tensor, ...]:
    """The per-token ``cos``/``sin`` rows StreamVGGT's 2-D RoPE gathers at every call, gathered once.

    Parameters
    ----------
    rope : StreamVGGT ``RotaryPositionEmbedding2D``
    positions : LongTensor[B, N, 2]
        The frame's (y, x) token positions (static for the stream).
    head_dim : int
        Features per head (half rotate with y, half with x).
    dtype : torch.dtype
        The dtype of the tokens RoPE receives (the q/k norm's output dtype).

    Returns
    -------
    (cos_y, sin_y, cos_x, sin_x), each Tensor[B, 1, N, head_dim // 2]
    """
    size = int(positions.max()) + 1  # read once, at set-up
    cos, sin = rope._compute_frequency_components(head_dim // 2, size, positions.device, dtype)
    rows = []
    for axis in (0, 1):
        rows += [F.embedding(positions[..., axis], cos)[:, None], F.embedding(positions[..., axis], sin)[:, None]]
    return tuple(rows)


def _rotate_half(x: torch.Tensor) -> torch.Tensor:
    half = x.shape[-1] // 2
    return torch.cat((-x[..., half:], x[..., :half]), dim=-1)


def apply_rope(tokens: torch.Tensor, tables: tuple[torch.Tensor, ...]) -> torch.Tensor:
    """2-D RoPE of ``tokens`` [B, H, N, D] from :func:`rope_tables` (y on the first half of D, x on the second)."""
    cos_y, sin_y, cos_x, sin_x = tables
    y, x = tokens.chunk(2, dim=-1)
    y = y * cos_y + _rotate_half(y) * sin_y
    x = x * cos_x + _rotate_half(x) * sin_x
    return torch.cat((y, x), dim=-1)


def _qkv(attn, x: torch.Tensor, tables):
    rotate = None if tables is None else (lambda t: apply_rope(t, tables))
    q, k, v = new_frame_qkv(attn, x, None, rotate=rotate)
    return q.to(v.dtype), k, v  # SDPA and the pool kernel take q in the compute dtype (autocast casts it so)


def _frame_block(block, x: torch.Tensor, tables) -> torch.Tensor:
    """StreamVGGT's frame ``Block.forward`` in eval mode: attention over this frame's tokens, then the MLP."""
    B, N, _ = x.shape
    q, k, v = _qkv(block.attn, block.norm1(x), tables)
    out = F.scaled_dot_product_attention(q, k, v)
    x = x + block.ls1(finish_attention(block.attn, out, B, N))
    return x + block.ls2(block.mlp(block.norm2(x)))


def _global_after(block, x: torch.Tensor, attended: torch.Tensor) -> torch.Tensor:
    """The rest of a global block once its attention output ``attended`` [B, H, N, D] is known."""
    B, N, _ = x.shape
    x = x + block.ls1(finish_attention(block.attn, attended, B, N))
    return x + block.ls2(block.mlp(block.norm2(x)))


def _global_before(block, x: torch.Tensor, tables):
    """A global block up to its attention: the new frame's q, k, v [B, H, N, D] in the compute dtype."""
    return _qkv(block.attn, block.norm1(x), tables)


def _first_segment(frame_block, global_block, tokens, tables):
    x = _frame_block(frame_block, tokens, tables)
    return (x, *_global_before(global_block, x, tables))


def _middle_segment(previous_global, frame_block, global_block, x_frame, attended, tables, emit: bool):
    g = _global_after(previous_global, x_frame, attended)
    output = torch.cat([x_frame, g], dim=-1) if emit else None  # the previous depth's [B, N, 2C] tokens
    x = _frame_block(frame_block, g, tables)
    return (output, x, *_global_before(global_block, x, tables))


def _last_segment(previous_global, x_frame, attended):
    return torch.cat([x_frame, _global_after(previous_global, x_frame, attended)], dim=-1)


def embed_tokens(patch_embed, images, mean, std, camera, register) -> torch.Tensor:
    """images [B, S, 3, H, W] -> the aggregator's input tokens [B*S, 1 + R + patches, C]: normalised, patch-embedded,
    after the camera [B, 1, C] and register [B, R, C] tokens (both frame-step paths)."""
    B, S, C_in, H, W = images.shape
    patches = patch_embed(((images - mean) / std).reshape(B * S, C_in, H, W))
    if isinstance(patches, dict):
        patches = patches["x_norm_patchtokens"]
    return torch.cat([camera, register, patches], dim=1)


def _segment_blockers(agg) -> list[str]:
    """Why ``agg``'s blocks cannot run as segments (empty: they can): what :class:`StepBlocks` refuses."""
    problems = []
    for kind in ("frame_blocks", "global_blocks"):
        for i, block in enumerate(getattr(agg, kind)):
            attn = block.attn
            if getattr(attn, "fused_attn", True) is not True:
                problems.append(f"{kind}[{i}].attn.fused_attn is off")
            for name in ("norm1", "norm2", "mlp", "ls1", "ls2"):
                if not hasattr(block, name):
                    problems.append(f"{kind}[{i}] has no {name}")
    return problems


#: The ``torch.compile`` backend of the segments: inductor. Tests on the CPU set ``"aot_eager"`` to check the
#: tracing (one graph per segment kind, no break) without inductor's C++ builds.
COMPILE_BACKEND = "inductor"


class Compiled:
    """``fn`` through ``torch.compile`` (inductor's default mode), eager if compiling fails (said once)."""

    def __init__(self, fn, enabled: bool):
        self.fn = fn
        self.compiled = torch.compile(fn, dynamic=False, backend=COMPILE_BACKEND) if enabled else None

    def __call__(self, *args):
        if self.compiled is None:
            return self.fn(*args)
        try:
            return self.compiled(*args)
        except Exception as err:  # a missing compiler toolchain, an inductor failure: the eager function runs
            warnings.warn(
                f"fvkv: torch.compile of the frame step failed ({type(err).__name__}: {str(err).splitlines()[0]}); "
                "running it uncompiled (stream(..., compile=False) skips the attempt)",
                RuntimeWarning,
                stacklevel=2,
            )
            self.compiled = None
            return self.fn(*args)


class StepBlocks:
    """The aggregator's blocks of one frame as segments around the global attentions (see the module doc).

    Parameters
    ----------
    agg : StreamVGGT ``Aggregator``
    positions : LongTensor[B, N, 2] or None
        The frame's token positions (None: a model without RoPE).
    q_dtype : torch.dtype
        The dtype RoPE sees (the q/k norms' output dtype under the step's autocast).
    compile : bool
        Run each segment through ``torch.compile``.
    needed : set of int
        Depths whose tokens the heads read; the others are not materialised.
    """

    def __init__(self, agg, positions, q_dtype: torch.dtype, *, compile: bool, needed: set[int]):
        problems = _segment_blockers(agg)
        if problems:
            raise ValueError(f"the segmented frame step cannot run this aggregator: {'; '.join(problems)}")
        self.agg = agg
        self.needed = set(needed)
        self.tables = None
        rope = getattr(agg, "rope", None)
        if rope is not None and positions is not None:
            head_dim = agg.global_blocks[0].attn.head_dim
            self.tables = rope_tables(rope, positions, head_dim, q_dtype)
            check_rope(rope, positions, self.tables, head_dim, q_dtype)
        self.embed = Compiled(embed_tokens, compile)
        self.first = Compiled(_first_segment, compile)
        self.middle = Compiled(_middle_segment, compile)
        self.last = Compiled(_last_segment, compile)
        self._parts = None

    def run(self, images, mean, std, camera, register, attend, part=None) -> list[torch.Tensor | None]:
        """One frame's aggregator tokens, [B, 1, P, 2C] per depth (None where no head reads it).

        ``attend(layer, q, k, v) -> Tensor[B, H, N, D]`` writes the new frame into the cache and attends over
        it (the step's cached attention); ``part(name)`` (optional) is a context manager around each part
        (``"embed"``, ``"frame_blocks"``, ``"global_blocks"``, ``"attention"``) for the benchmarks' timing,
        which then runs the parts unfused.
        """
        agg = self.agg
        depth = len(agg.global_blocks)
        if part is not None:
            return self._run_by_part(images, mean, std, camera, register, attend, part)
        tokens = self.embed(agg.patch_embed, images, mean, std, camera, register)
        B, P, C = tokens.shape
        outputs: list[torch.Tensor | None] = [None] * depth
        x, q, k, v = self.first(agg.frame_blocks[0], agg.global_blocks[0], tokens, self.tables)
        for i in range(1, depth):
            attended = attend(i - 1, q, k, v)
            out, x, q, k, v = self.middle(
                agg.global_blocks[i - 1], agg.frame_blocks[i], agg.global_blocks[i], x, attended, self.tables,
                i - 1 in self.needed,
            )  # fmt: skip
            outputs[i - 1] = None if out is None else out.reshape(B, 1, P, 2 * C)
        attended = attend(depth - 1, q, k, v)
        outputs[depth - 1] = self.last(agg.global_blocks[depth - 1], x, attended).reshape(B, 1, P, 2 * C)
        return outputs

    def _run_by_part(self, images, mean, std, camera, register, attend, part):
        agg = self.agg
        if self._parts is None:  # one compiled function per part, made at the first timed frame
            enabled = self.embed.compiled is not None
            self._parts = tuple(Compiled(fn, enabled) for fn in (_frame_block, _global_before, _global_after))
        frame, before, after = self._parts
        with part("embed"):
            tokens = self.embed(agg.patch_embed, images, mean, std, camera, register)
        B, P, C = tokens.shape
        outputs: list[torch.Tensor | None] = []
        x = tokens
        for i, (frame_block, global_block) in enumerate(zip(agg.frame_blocks, agg.global_blocks)):
            with part("frame_blocks"):
                x = frame(frame_block, x, self.tables)
            with part("global_blocks"):
                q, k, v = before(global_block, x, self.tables)
            with part("attention"):
                attended = attend(i, q, k, v)
            with part("global_blocks"):
                g = after(global_block, x, attended)
                outputs.append(torch.cat([x, g], dim=-1).reshape(B, 1, P, 2 * C))
            x = g
        return outputs


def check_rope(rope, positions, tables, head_dim: int, dtype: torch.dtype) -> None:
    """Raise ``ValueError`` unless :func:`apply_rope` with ``tables`` equals ``rope``'s own forward bit for bit."""
    B, N = positions.shape[:2]
    generator = torch.Generator(device="cpu").manual_seed(0)
    probe = torch.randn(B, 2, N, head_dim, generator=generator).to(device=positions.device, dtype=dtype)
    expected = type(rope).forward(rope, probe, positions)
    if not torch.equal(apply_rope(probe, tables), expected):
        raise ValueError(
            "the model's RoPE does not match StreamVGGT's 2-D RoPE that the segmented frame step reproduces"
        )


def needed_depths(model, depth: int, heads: set[str]) -> set[int]:
    """Depths whose aggregator tokens the camera head and the ``heads`` read (every depth when unknown)."""
    needed = {depth - 1}  # the camera head reads the last
    for name, head in (("depth", "depth_head"), ("points", "point_head")):
        if name in heads:
            layers = getattr(getattr(model, head, None), "intermediate_layer_idx", None)
            if layers is None:
                return set(range(depth))
            needed |= {i % depth for i in layers}
    return needed

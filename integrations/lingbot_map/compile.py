"""``torch.compile`` of a patched LingBot-Map's per-frame blocks, for the length of a stream (``stream(compile=)``).

What is compiled, by inductor in its ``"default"`` mode (no CUDA graphs of its own: fvkv's
:class:`~fvkv.integrations.lingbot_map.graph.GraphedLingBotStep` captures the whole frame, and inductor's kernels
are recorded into that graph like any other):

- every frame block (``aggregator.frame_blocks``) and every block of a ViT patch embedding
  (``aggregator.patch_embed.blocks``), whole;
- every patched global block, in two segments around fvkv's memory: *before the cache* (``norm1``, ``qkv``,
  ``q_norm``/``k_norm``, 2-D RoPE) and *after the attention* (``proj``, ``ls1``, residual, ``norm2``, MLP,
  ``ls2``, residual). Between them the cache write, the tiers' masks and the attention stay eager: host decisions
  (phase, tier, keyframe) pick those per frame, and they are a handful of kernels each. LingBot-Map's 3-D RoPE
  takes a complex position tensor, which inductor does not take as a graph input, so it stays eager too.

Only single-frame calls run compiled. The scale phase (``F`` frames in one call, once per stream) runs the same
modules eagerly, so that a second shape is never compiled (``dynamic=False``: one static graph per segment).

**Weights cast once.** Under autocast every ``nn.Linear`` casts its fp32 weight and bias to the compute dtype at
every call (with autocast's cache off, as a captured graph needs: some 800 casts per frame). While compiled, the
``nn.Linear`` layers of the compiled blocks hold copies in the compute dtype instead: the very values autocast
would make, made once per stream. :meth:`CompiledBlocks.close` puts the user's own ``Parameter`` objects back,
so the model after the stream is the model before it, bit for bit. Layer norms, layer scales and biases of other
layers keep their fp32 weights (autocast runs layer norms in fp32 anyway).

**Toolchain.** Inductor needs Triton on CUDA and a C++ compiler on the CPU. Where that is missing, or the
compiler fails on the first call, one line says so (a ``RuntimeWarning``) and the stream runs eagerly.
"""

from __future__ import annotations

import os
import shutil
import warnings
from collections.abc import Callable

import torch
from torch import nn

from fvkv.integrations._compile import COMPILE_ALWAYS

#: ``compile`` of :func:`fvkv.integrations.lingbot_map.stream` besides True and False: the adapters' one word.
FORCE = COMPILE_ALWAYS
_BACKENDS = ("inductor", "aot_eager", "eager")


def resolve_compile(flag, device: torch.device) -> str | None:
    """``stream``'s ``compile`` argument -> the torch.compile backend to use, or None for no compile.

    ``True``: inductor on CUDA; accepted on the CPU, where it compiles nothing (a CPU stream is a test or a
    demo, and inductor's C++ build takes minutes on a small machine). ``False``: nothing. ``"always"``: inductor
    on any device. A backend name (``"inductor"``, ``"aot_eager"``, ``"eager"``): that backend on any device
    (``"aot_eager"`` traces exactly what inductor would get, without code generation: the CPU tests' choice).
    """
    if flag is False or flag is None:
        return None
    if flag is True:
        return "inductor" if torch.device(device).type == "cuda" else None
    if flag == FORCE:
        return "inductor"
    if isinstance(flag, str) and flag in _BACKENDS:
        return flag
    raise ValueError(f"compile must be True, False, {FORCE!r} or a backend name in {_BACKENDS}, got {flag!r}")


def toolchain_problem(backend: str, device: torch.device) -> str | None:
    """Why ``backend`` cannot compile for ``device`` here (None: it can). Only inductor generates code."""
    if backend != "inductor":
        return None
    if torch.device(device).type == "cuda":
        try:
            from torch.utils._triton import has_triton
        except ImportError:  # a torch without the helper: ask triton itself
            has_triton = None
        if has_triton is not None and not has_triton():
            return "inductor needs Triton for CUDA, and triton does not import"
        return None
    compilers = [os.environ.get("CXX")] if os.environ.get("CXX") else ["g++", "c++", "clang++"]
    if not any(shutil.which(c) for c in compilers):
        return f"inductor needs a C++ compiler for the CPU, and none of {compilers} is on PATH"
    return None


def _backend_failure_types() -> tuple[type[BaseException], ...]:
    """The exceptions by which a compiler (not the model) fails: these fall back to eager, others propagate."""
    types: list[type[BaseException]] = []
    try:
        from torch._dynamo.exc import BackendCompilerFailed

        types.append(BackendCompilerFailed)
    except ImportError:
        pass
    try:
        from torch._inductor.exc import InductorError

        types.append(InductorError)
    except ImportError:
        pass
    return tuple(types)


def before_cache(block, x: torch.Tensor, pos: torch.Tensor | None, rope_2d: bool):
    """A global block's work before fvkv's memory: x [B, T, C] -> q, k, v [B, H, T, D] (k in v's dtype).

    ``norm1``, ``qkv``, ``q_norm``/``k_norm`` and, with ``rope_2d``, the 2-D RoPE of ``pos`` [B, T, 2], as
    LingBot-Map's attention computes them. The 3-D RoPE is applied by the caller (see the module docstring).
    """
    attn = block.attn
    B, T, _ = x.shape
    qkv = attn.qkv(block.norm1(x)).reshape(B, T, 3, attn.num_heads, attn.head_dim)
    q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)
    q, k = attn.q_norm(q), attn.k_norm(k)
    if rope_2d:
        q, k = attn.rope(q, pos), attn.rope(k, pos)
    return q, k, v


def after_attention(block, x: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """A global block's work after the attention: out [B, H, T, D] and the block input x [B, T, C] -> [B, T, C]."""
    attn = block.attn
    B, T, _ = x.shape
    out = attn.proj(out.transpose(1, 2).reshape(B, T, attn.num_heads * attn.head_dim))
    drop = getattr(attn, "proj_drop", None)
    x = x + block.ls1(drop(out) if drop is not None else out)
    return x + block.ls2(block.mlp(block.norm2(x)))


class GlobalParts:
    """The two segments a patched global block runs around fvkv's memory (eager: the plain functions)."""

    def __init__(self, before: Callable = before_cache, after: Callable = after_attention):
        self.before, self.after = before, after


class CompiledBlocks:
    """The compiled per-frame blocks of a patched LingBot-Map model, for one stream (see the module docstring).

    Parameters
    ----------
    handle : LingBotMapHandle
    amp_dtype : torch.dtype or None
        The stream's autocast dtype: the compiled blocks' ``nn.Linear`` weights are cast to it once (None: the
        stream runs in fp32, nothing is cast).
    backend : str
        torch.compile's backend (``"inductor"``; ``"aot_eager"`` in the CPU tests).

    Attributes
    ----------
    active : bool
        Whether calls run compiled now (set by the stream: single-frame calls only).
    fallback : str or None
        Why the stream fell back to eager (the compiler failed on a first call), or None.
    modules : int
        Blocks compiled whole (frame blocks and patch-embedding blocks).
    """

    def __init__(self, handle, amp_dtype: torch.dtype | None, backend: str = "inductor"):
        self.handle = handle
        self.active = False
        self.fallback: str | None = None
        self._failures = _backend_failure_types()
        self._casts: list[tuple[nn.Module, str, nn.Parameter]] = []
        self._patched: list[nn.Module] = []
        agg = handle.model.aggregator
        compile_ = dict(backend=backend, dynamic=False, fullgraph=False)
        if backend == "inductor":
            compile_["mode"] = "default"  # no CUDA graphs of inductor's own: fvkv captures the frame
        # One compiled function per block class, called with the block as its first argument: dynamo lifts a
        # module argument's parameters to graph inputs, so the 24 blocks of a class share one graph (a compiled
        # bound method per block would be 24 guarded entries of one code object, past dynamo's cache limit).
        whole: dict[type, Callable] = {}
        blocks = list(getattr(agg, "frame_blocks", None) or [])
        blocks += list(getattr(getattr(agg, "patch_embed", None), "blocks", None) or [])
        from torch._dynamo.eval_frame import OptimizedModule

        for block in blocks:
            cls = type(block)
            if "forward" in vars(block) or isinstance(block, OptimizedModule):
                continue  # already patched or compiled by someone else: leave it
            if cls not in whole:
                whole[cls] = torch.compile(cls.forward, **compile_)
            handle.patch_method(block, "forward", self._switch(cls.forward, whole[cls]))
            self._patched.append(block)
        self.modules = len(self._patched)
        parts = GlobalParts(
            self._switch(before_cache, torch.compile(before_cache, **compile_)),
            self._switch(after_attention, torch.compile(after_attention, **compile_)),
        )
        self._eager_parts, handle.parts = handle.parts, parts
        if amp_dtype is not None:
            for block in [*self._patched, *agg.global_blocks]:
                self._cast_linears(block, amp_dtype)

    def _switch(self, eager: Callable, compiled: Callable) -> Callable:
        """A function that runs ``compiled`` while :attr:`active` (and no fallback), else ``eager``."""
        blocks = self

        def run(*args, **kwargs):
            if not blocks.active or blocks.fallback is not None:
                return eager(*args, **kwargs)
            try:
                return compiled(*args, **kwargs)
            except blocks._failures as err:
                blocks.fallback = f"{type(err).__name__}: {str(err).strip().splitlines()[0] if str(err) else ''}"
                warnings.warn(
                    f"fvkv: torch.compile failed, LingBot-Map runs eagerly ({blocks.fallback[:200]})",
                    RuntimeWarning,
                    stacklevel=2,
                )
                return eager(*args, **kwargs)

        return run

    def _cast_linears(self, block: nn.Module, dtype: torch.dtype) -> None:
        for module in block.modules():
            if type(module) is not nn.Linear:  # exactly what autocast casts; subclasses may do more
                continue
            for name in ("weight", "bias"):
                param = module._parameters.get(name)
                if param is None or not param.is_floating_point() or param.dtype == dtype:
                    continue
                self._casts.append((module, name, param))
                module._parameters[name] = nn.Parameter(param.detach().to(dtype), requires_grad=False)

    def close(self) -> None:
        """Put back every block's own ``forward``, the eager global segments and the user's ``Parameter`` objects."""
        for module, name, param in reversed(self._casts):
            module._parameters[name] = param
        self._casts = []
        for block in self._patched:
            self.handle.unpatch_method(block, "forward")
        self._patched = []
        self.handle.parts = self._eager_parts
        self.active = False


def start(handle, device: torch.device, amp_dtype: torch.dtype | None, flag) -> CompiledBlocks | None:
    """:class:`CompiledBlocks` for a stream per ``flag`` (see :func:`resolve_compile`), or None (eager).

    A missing toolchain is one ``RuntimeWarning`` line and None.
    """
    backend = resolve_compile(flag, device)
    if backend is None:
        return None
    problem = toolchain_problem(backend, device)
    if problem is not None:
        warnings.warn(f"fvkv: compile off, LingBot-Map runs eagerly: {problem}", RuntimeWarning, stacklevel=3)
        return None
    return CompiledBlocks(handle, amp_dtype, backend)

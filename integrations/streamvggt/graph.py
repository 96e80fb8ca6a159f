"""``GraphedFrameStep``: StreamVGGT's frame step captured as CUDA graphs and replayed (``cuda_graph=True``)."""

from __future__ import annotations

import torch

from fvkv.integrations.streamvggt.step import FrameStep


class GraphedFrameStep:
    """Replays captured :class:`FrameStep` s: one graph for the warm-up, one once the pool is full.

    What ``stream(..., cuda_graph=True)`` runs; ``GraphedFrameStep(step)(image)`` is called like ``step(image)``
    (``image`` [B, 3, H, W] on a CUDA device) and returns the same outputs.

    The two phases differ in shape-free ways only (warm-up attends through a mask, a full pool without
    one), so each phase is one graph. Both are made at the stream's first frame, which runs eagerly: after
    it, each phase is rehearsed (:meth:`FrameStep.rehearsal`) once eagerly, so that every kernel the graph
    records has run, then captured, and the rehearsals are undone. Every later frame is then one replay,
    with no eager frame or capture in the stream's middle. With anchors the warm-up is replayed too: the
    cache learns that the pool filled from an asynchronous read-back (:meth:`fvkv.FrameKVCache.replayed`), and
    the masked warm-up program stays exact over a full pool until the switch. The graphs share one memory pool
    (they never run at the same time) and both live as long as the runner: freeing the warm-up graph would give back
    only its outputs, and destroying a graph may release the cuBLAS workspace the other one records.

    A runner made for a resumed stream (:meth:`FrameStep.resume`) treats its first frame as a stream's first:
    eager, then both phases captured ahead, so the graphs record the loaded state's buffers.

    While an attention hook is registered (:meth:`StreamVGGTHandle.register_attention_hook`) frames run
    eagerly, and a stream that starts with one is not captured: a hook is Python, which a replay skips.

    Parameters
    ----------
    step : FrameStep
        The eager step (its handle's cache is allocated at the first frame).
    rewarm : bool
        Capture the warm-up graph even when the pool is already full after the first frame: lanes restarted
        by ``cache.reset(lanes=...)`` take the pool back to its warm-up (the multi-stream runner's case).

    Attributes
    ----------
    replays : dict
        Replays per phase (``"warmup"``, ``"steady"``) since construction.
    eager_steps : int
        Frames run eagerly (the first, and those with an attention hook).
    """

    def __init__(self, step: FrameStep, *, rewarm: bool = False):
        self.step = step
        self.rewarm = rewarm
        self.graphs: dict[str, tuple[torch.cuda.CUDAGraph, dict[str, torch.Tensor]]] = {}
        self.static_image: torch.Tensor | None = None
        self.replays = {"warmup": 0, "steady": 0}
        self.eager_steps = 0

    def __call__(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        handle = self.step.handle
        if handle.has_attention_hooks:
            self.eager_steps += 1
            return self.step(image)
        cache = handle.cache
        # A stream's first frame, or the first this runner sees of a resumed one (its graphs are captured then).
        if cache is None or cache.frames_seen == 0 or (self.eager_steps == 0 and not self.graphs):
            self.eager_steps += 1
            out = self.step(image)
            self._capture_ahead(image)
            return out
        phase = "steady" if cache.is_full else "warmup"
        if phase not in self.graphs:
            self.eager_steps += 1
            return self.step(image)
        graph, static_out = self.graphs[phase]
        self.static_image.copy_(image)
        graph.replay()
        cache.replayed()
        self.replays[phase] += 1
        return {k: v.clone() for k, v in static_out.items()}

    def _capture_ahead(self, image: torch.Tensor) -> None:
        cache = self.step.handle.cache
        self.static_image = image.clone()
        pool = torch.cuda.graph_pool_handle()
        warmup = cache.warmup_replayable and (self.rewarm or not cache.is_full)
        phases = (["warmup"] if warmup else []) + ["steady"]
        for phase in phases:  # captured in the order they replay (their memory is shared)
            full = phase == "steady"
            with self.step.rehearsal(full=full):
                self.step(self.static_image)
            torch.cuda.synchronize()
            graph = torch.cuda.CUDAGraph()
            with self.step.rehearsal(full=full), torch.cuda.graph(graph, pool=pool):
                # Capture records the step and runs its Python bookkeeping without running its kernels.
                self.graphs[phase] = (graph, self.step(self.static_image))

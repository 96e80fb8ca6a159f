"""The camera head's bounded cache: one entry per refinement iteration, following a global layer's slots.

StreamVGGT's camera head runs ``I`` refinement iterations per frame; each of its trunk blocks appends one
key/value per iteration to its own cache, so iteration ``j`` of frame ``t`` attends to every earlier
frame's ``I`` entries and to iterations ``0..j`` of frame ``t``. Here the entries live in a static pool
``[T, B, H, P, I, D]`` whose slot ``s`` belongs to whatever frame occupies slot ``s`` of the followed
global layer, so the camera head remembers exactly the frames that layer retains. A mask per iteration
keeps the within-frame semantics: the current frame's later iterations are not visible yet.

The followed cache is read through its public accessors only (``slot_occupied``, ``write_slots``: live
device tensors), so following it costs no host sync and stays capturable in a CUDA graph.
"""

from __future__ import annotations

import torch

from fvkv.cache import FrameKVCache


class CameraFollowerCache:
    """Per-iteration K/V of the camera trunk blocks, slot-aligned with ``follow_layer`` of ``frames``.

    Parameters
    ----------
    frames : FrameKVCache
        The global layers' cache whose slots this cache follows.
    follow_layer : int
        The global layer whose retained frames the camera head remembers (StreamVGGT: the last one).
    num_blocks, num_heads, head_dim, iterations : int
    dtype : torch.dtype
    """

    def __init__(
        self,
        frames: FrameKVCache,
        follow_layer: int,
        num_blocks: int,
        num_heads: int,
        head_dim: int,
        iterations: int,
        dtype: torch.dtype,
    ):
        self.frames = frames
        self.follow_layer = follow_layer
        self.iterations = iterations
        B, P = frames.cfg.batch_size, frames.cfg.num_slots
        device = frames.device
        self.k_pool = torch.zeros(num_blocks, B, num_heads, P, iterations, head_dim, dtype=dtype, device=device)
        self.v_pool = torch.zeros_like(self.k_pool)
        self._k_views = [self.k_pool[i].view(B, num_heads, P * iterations, head_dim) for i in range(num_blocks)]
        self._v_views = [self.v_pool[i].view(B, num_heads, P * iterations, head_dim) for i in range(num_blocks)]
        self._rows = torch.arange(B, device=device)
        self._slot_ids = torch.arange(P, device=device)
        self._iter_ids = torch.arange(iterations, device=device)
        self._masks = torch.zeros(iterations, B, 1, 1, P * iterations, dtype=torch.bool, device=device)
        self._calls = [0] * num_blocks

    @property
    def dtype(self) -> torch.dtype:
        return self.k_pool.dtype

    def nbytes(self) -> int:
        return self.k_pool.nbytes + self.v_pool.nbytes

    def begin_frame(self, iterations: int) -> None:
        """Start the camera head of the current frame (``iterations`` refinement steps)."""
        if iterations != self.iterations:
            raise ValueError(f"num_iterations changed from {self.iterations} to {iterations} within a stream")
        self._calls = [0] * len(self._calls)
        occupied = self.frames.slot_occupied(self.follow_layer)  # [B, P]: retained, or this frame's slot
        current = self._slot_ids == self.frames.write_slots(self.follow_layer)[:, None]  # [B, P]
        # visible[j, b, s, i]: slot s holds a frame, and if it is the current frame, iteration i <= j.
        later = self._iter_ids[None, :] > self._iter_ids[:, None]  # [j, i]
        visible = occupied[None, :, :, None] & ~(current[None, :, :, None] & later[:, None, None, :])
        B, P, I = occupied.shape[0], occupied.shape[1], self.iterations
        self._masks.view(I, B, P, I).copy_(visible)

    def update(self, block: int, key: torch.Tensor, value: torch.Tensor):
        """Store this iteration's entry of one trunk block; return its K/V views and the mask.

        Parameters
        ----------
        block : int
        key, value : Tensor[B, H, 1, D]

        Returns
        -------
        keys, values : Tensor[B, H, P*I, D]
        mask : BoolTensor[B, 1, 1, P*I]
        """
        j = self._calls[block]
        if j >= self.iterations:
            raise RuntimeError(f"camera trunk block {block} was called more than {self.iterations} times in one frame")
        self._calls[block] = j + 1
        slots = self.frames.write_slots(self.follow_layer)  # [B]: where this frame is written
        self.k_pool[block, :, :, :, j][self._rows, :, slots] = key[:, :, 0]
        self.v_pool[block, :, :, :, j][self._rows, :, slots] = value[:, :, 0]
        return self._k_views[block], self._v_views[block], self._masks[j]

    def state_dict(self) -> dict:
        """A snapshot (copies) of the camera head's entries: ``k_pool``, ``v_pool`` [T, B, H, P, I, D], ``iterations``.

        The masks and the per-block call counts are rebuilt at every frame (:meth:`begin_frame`), so they are no
        part of the state; take it between frames.
        """
        return {"iterations": self.iterations, "k_pool": self.k_pool.clone(), "v_pool": self.v_pool.clone()}

    def check_state_dict(self, state) -> None:
        """Raise ``TypeError``/``ValueError`` naming the key unless ``state`` is a :meth:`state_dict` of this cache's
        shape and dtype, with finite entries; nothing is changed."""
        if not isinstance(state, dict):
            raise TypeError(
                f"the camera state must be a dict (CameraFollowerCache.state_dict()), got {type(state).__name__}"
            )
        keys = {"iterations", "k_pool", "v_pool"}
        if set(state) != keys:
            raise ValueError(f"the camera state must have the keys {sorted(keys)}, got {sorted(map(str, state))}")
        if state["iterations"] != self.iterations:
            raise ValueError(
                f"the camera state has {state['iterations']!r} refinement iterations per frame, the camera head "
                f"runs {self.iterations}"
            )
        for name in ("k_pool", "v_pool"):
            value, target = state[name], getattr(self, name)
            want = f"a {target.dtype} tensor of shape {list(target.shape)}"
            if not isinstance(value, torch.Tensor):
                raise TypeError(f"camera state[{name!r}] must be {want}, got {type(value).__name__}")
            if value.shape != target.shape or value.dtype != target.dtype or value.layout != torch.strided:
                raise ValueError(
                    f"camera state[{name!r}] must be {want}, got a {value.dtype} tensor of shape {list(value.shape)}"
                )
            if value.device.type == "meta" or not bool(torch.isfinite(value).all()):
                raise ValueError(f"camera state[{name!r}] holds NaN, inf or no data: the stream it resumes is corrupt")

    def load_state_dict(self, state: dict) -> None:
        """Copy a :meth:`state_dict` in (in place: views and captured graphs stay valid); checked first
        (:meth:`check_state_dict`), so a load that raises changes nothing."""
        self.check_state_dict(state)
        self.k_pool.copy_(state["k_pool"])
        self.v_pool.copy_(state["v_pool"])
        self._calls = [0] * len(self._calls)

    def reset(self) -> None:
        self.k_pool.zero_()
        self.v_pool.zero_()
        self._masks.zero_()
        self._calls = [0] * len(self._calls)

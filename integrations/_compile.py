"""What ``stream(..., compile=)`` means, for every host model: the one vocabulary of the flag."""

from __future__ import annotations

import torch

#: ``compile`` besides True and False: compile on any device (on the CPU through inductor's C++ backend).
COMPILE_ALWAYS = "always"


def compile_enabled(flag, device) -> bool:
    """Whether a stream on ``device`` compiles its frame step: ``compile=True`` on CUDA only (on the CPU it
    compiles nothing), ``"always"`` on any device, ``False`` never.

    Raises
    ------
    ValueError
        ``flag`` is neither a bool nor ``"always"``.
    """
    if isinstance(flag, bool):
        return flag and torch.device(device).type == "cuda"
    if flag == COMPILE_ALWAYS:
        return True
    raise ValueError(f"compile must be True, False or {COMPILE_ALWAYS!r}, got {flag!r}")

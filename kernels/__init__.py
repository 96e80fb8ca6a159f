"""Triton kernels behind ``fvkv.ops`` (installed as ``fvkv.kernels``; imports triton, so it is imported lazily)."""

"""Adapters that patch installed host models to use ``FrameKVCache`` (installed as ``fvkv.integrations``)."""

"""Adapters that patch installed host models to use fvkv's bounded caches (installed as ``fvkv.integrations``).

``fvkv.integrations.streamvggt`` is the StreamVGGT adapter; ``docs/streamvggt.md`` describes the host
model's cache protocol it patches.
"""

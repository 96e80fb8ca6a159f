"""Adapters that patch installed host models to use fvkv's bounded caches (installed as ``fvkv.integrations``).

``fvkv.integrations.streamvggt`` is the StreamVGGT adapter and ``fvkv.integrations.lingbot_map`` the
LingBot-Map one; ``docs/streamvggt.md`` and ``docs/lingbot-map.md`` describe the host models' cache protocols
they patch.
"""

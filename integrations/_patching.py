"""Methods bound on a host model's module instances, recorded so that reverting puts back exactly what was there.

Both adapters patch per instance: the class keeps its method, the instance gets a bound function, and the
first patch of each ``(module, name)`` records what the instance itself had (usually nothing). Reverting
restores those records newest first, so the model is bit-for-bit what it was.
"""

from __future__ import annotations

import types

#: "The instance had no such attribute": revert deletes instead of restoring.
_MISSING = object()


class InstancePatches:
    """The record of every method bound on module instances, in patching order."""

    def __init__(self):
        # (id(module), name) -> (module, name, what the instance had, or _MISSING)
        self._originals: dict[tuple[int, str], tuple[object, str, object]] = {}

    def patch(self, module, name: str, function) -> None:
        """Bind ``function`` as ``module.<name>`` on this instance only (a repeat patch keeps the first record)."""
        key = (id(module), name)
        if key not in self._originals:
            self._originals[key] = (module, name, vars(module).get(name, _MISSING))
        setattr(module, name, types.MethodType(function, module))

    def unpatch(self, module, name: str) -> None:
        """Undo the patch of ``module.<name>`` alone (no-op if it is not patched)."""
        record = self._originals.pop((id(module), name), None)
        if record is not None:
            self._put_back(*record)

    def restore(self) -> None:
        """Undo every :meth:`patch`, newest first, and forget them."""
        for record in reversed(list(self._originals.values())):
            self._put_back(*record)
        self._originals.clear()

    @staticmethod
    def _put_back(module, name: str, original) -> None:
        if original is _MISSING:
            if name in vars(module):
                delattr(module, name)
        else:
            setattr(module, name, original)


#: The attribute under which each adapter keeps its handle on a patched model, and the adapter's name.
ADAPTER_MARKS = {"_fvkv_handle": "StreamVGGT", "_fvkv_lingbot_handle": "LingBot-Map"}


def check_not_patched_by_another(model, own_mark: str) -> None:
    """Raise ``ValueError`` when another fvkv adapter has patched ``model`` (two would patch one attention)."""
    for mark, name in ADAPTER_MARKS.items():
        if mark != own_mark and getattr(model, mark, None) is not None:
            raise ValueError(f"model is patched by fvkv's {name} adapter: call that adapter's revert_fvkv(model) first")

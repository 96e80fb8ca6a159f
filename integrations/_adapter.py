"""What every host-model adapter shares: the handle's patch records, revert, the context manager, the options.

An adapter patches a model in place and keeps its handle on the model under its own attribute
(:attr:`AdapterHandle.MARK`). :class:`AdapterHandle` holds the record of every method the adapter bound
(:class:`~fvkv.integrations._patching.InstancePatches`), refuses a model another adapter or other options
patched, marks the model and takes everything back on :meth:`~AdapterHandle.revert`. :func:`revert_adapter` and
:func:`patching` are what each adapter's ``revert_fvkv`` and context manager run; :func:`resolve_adapter_retention`
reads the retention options both adapters take.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import ClassVar, TypeVar

from fvkv.integrations._patching import InstancePatches, check_not_patched_by_another
from fvkv.options import RetentionOptions, resolve_retention

#: FrameKVConfig fields an adapter infers from the model and the first frame, never passed as options.
INFERRED_FIELDS = ("num_layers", "num_heads", "head_dim", "tokens_per_frame", "batch_size", "dtype")

Handle = TypeVar("Handle", bound="AdapterHandle")


class AdapterHandle:
    """The base of an adapter's handle: what it patched on ``model``, and how to take it back.

    Subclasses set :attr:`MARK` (the model attribute the handle lives under, one of
    :data:`fvkv.integrations._patching.ADAPTER_MARKS`) and call ``super().__init__(model)``.

    Attributes
    ----------
    model : torch.nn.Module
        The patched model.
    """

    #: The attribute of the model that holds its handle while it is patched.
    MARK: ClassVar[str]

    def __init__(self, model):
        self.model = model
        self._patches = InstancePatches()

    def patch_method(self, module, name: str, function) -> None:
        """Bind ``function`` as ``module.<name>`` on this instance only; :meth:`revert` undoes it.

        The first patch of ``(module, name)`` records what the instance had (usually nothing: the method then
        comes from the class), and revert puts exactly that back. Patching the same pair again replaces the
        function and keeps the first record.
        """
        self._patches.patch(module, name, function)

    def unpatch_method(self, module, name: str) -> None:
        """Undo the patch of ``module.<name>`` alone (no-op if it is not patched)."""
        self._patches.unpatch(module, name)

    def applied_with(self) -> tuple:
        """The options the model was patched with, compared when it is patched again (override per adapter)."""
        raise NotImplementedError

    @classmethod
    def reusable(cls: type[Handle], model, options: tuple) -> Handle | None:
        """The handle to return when ``model`` is patched again with ``options``; None when it is not patched.

        Raises
        ------
        ValueError
            When another fvkv adapter patched ``model`` (two would patch one attention), or this one did with
            other options (revert first). Nothing is changed.
        """
        check_not_patched_by_another(model, cls.MARK)
        existing = cls.of(model)
        if existing is not None and existing.applied_with() != options:
            before = ", ".join(map(str, existing.applied_with()))
            raise ValueError(
                f"model is already patched with {before}; call revert_fvkv(model) before patching it with "
                f"{', '.join(map(str, options))}"
            )
        return existing

    def attach(self) -> None:
        """Mark the model as patched by this handle, once every patch is in place."""
        setattr(self.model, self.MARK, self)

    def revert(self) -> None:
        """Undo every patch, newest first, and take the mark off the model: it is bit-for-bit what it was."""
        self._patches.restore()
        if getattr(self.model, self.MARK, None) is self:
            delattr(self.model, self.MARK)

    @classmethod
    def of(cls: type[Handle], model) -> Handle | None:
        """The handle of ``model`` when this adapter has patched it, else None."""
        return getattr(model, cls.MARK, None)


def revert_adapter(model, kind: type[AdapterHandle]) -> None:
    """Undo adapter ``kind``'s patch of ``model`` (no-op if that adapter has not patched it)."""
    handle = kind.of(model)
    if handle is not None:
        handle.revert()


@contextlib.contextmanager
def patching(kind: type[Handle], apply: Callable[..., Handle], model, *args, **kwargs) -> Iterator[Handle]:
    """``apply(model, *args, **kwargs)`` for the ``with`` block; on exit, revert what it patched.

    A model that adapter ``kind`` had already patched with the same options (``apply`` returns that handle)
    stays patched on exit: the block leaves the model as it found it.
    """
    patched_before = kind.of(model) is not None
    handle = apply(model, *args, **kwargs)
    try:
        yield handle
    finally:
        if not patched_before:
            revert_adapter(model, kind)


def resolve_adapter_retention(retention: RetentionOptions | None, overrides: dict) -> RetentionOptions:
    """``retention`` with keyword ``overrides`` applied, as the adapters take them.

    The shapes inferred from the model (``num_heads``, ``dtype``, ...) raise ``ValueError`` naming them,
    ``mid_capacity=None`` raises with a pointer to :meth:`RetentionOptions.unbounded`, unknown names raise
    ``TypeError``. The result may be unbounded.
    """
    bad = sorted(set(overrides) & set(INFERRED_FIELDS))
    if bad:
        raise ValueError(f"options {bad} are inferred from the model and the first frame; do not pass them")
    if "mid_capacity" in overrides and overrides["mid_capacity"] is None:
        raise ValueError(
            "mid_capacity=None is not a capacity: for 'keep every frame' pass "
            "retention=RetentionOptions.unbounded() (stream() resolves it to the stream's length)"
        )
    return resolve_retention(retention, **overrides)

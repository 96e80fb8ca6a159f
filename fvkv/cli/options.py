"""The flags every ``fvkv`` command shares: retention options and the device.

:func:`add_retention_arguments` adds the flags of :class:`fvkv.RetentionOptions` to a parser (each command
picks the ones that make sense for it with ``which``), and :func:`retention_from_args` builds the options
back from the parsed arguments. Each flag's spelling, metavar, bounds and help come from its field's
metadata (:func:`fvkv.options.retention_knobs`), its default from ``RetentionOptions()`` unless the command
passes its own ``defaults`` (a benchmark measuring one configuration): one spelling and one meaning per knob
in every command. :func:`add_device_argument` and :func:`resolve_device` are the one ``--device`` convention.

This module imports neither torch nor fvkv's library at import time: the policy and backend registries
are read when a parser is built, torch when a device is resolved.
"""

from __future__ import annotations

import argparse
import os
import re

#: ``--memory``: not a RetentionOptions field; the command turns the budget into mid_capacity
#: (:func:`fvkv.memory.plan_memory`).
MEMORY_HELP = (
    "a memory budget ('8GiB', '500MB', bytes): M becomes the largest that fits with the model (not with --mid-capacity)"
)

#: The flags a command gets when it does not choose (``--unbounded`` only where a stream's length is known).
#: Keys are the flags without dashes (``"anchors"`` is ``--anchors``); each flag is declared once, on its
#: :class:`fvkv.RetentionOptions` field (:func:`fvkv.options.retention_knobs`).
DEFAULT_WHICH = (
    "mid_capacity",
    "anchors",
    "recent",
    "policy",
    "anchor_gap",
    "tau_conf",
    "tau_novel",
    "anchor_window",
    "seed",
    "backend",
)

_DEVICE = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")


def int_at_least(minimum: int):
    """An argparse ``type``: an int >= ``minimum``, else a usage error naming the flag."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value

    parse.__name__ = f"int>={minimum}"
    return parse


def fraction(text: str) -> float:
    """An argparse ``type``: a number in [0, 1] (a quantile, a share), else a usage error naming the flag."""
    value = _finite_float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {text!r}")
    return value


def _byte_size(text: str) -> int:
    from fvkv.memory import parse_bytes

    try:
        return parse_bytes(text, name="the budget")
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _finite_float(text: str) -> float:
    import math

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value


def retention_knobs_by_key() -> dict:
    """Every retention knob that has a flag, by the flag without dashes (``"anchors"`` -> ``num_anchors``'s knob)."""
    from fvkv.options import retention_knobs

    return {spec.key: spec for spec in retention_knobs() if spec.flag is not None}


def add_retention_arguments(
    parser,
    *,
    defaults=None,
    which=DEFAULT_WHICH,
    frame_policies_only: bool = False,
    helps: dict[str, str] | None = None,
    show_defaults: bool = False,
):
    """Add the shared retention flags to ``parser`` (or an argument group).

    Parameters
    ----------
    parser : argparse.ArgumentParser or argument group
    defaults : RetentionOptions, optional
        Default of each flag; ``RetentionOptions()`` when omitted (M = 16, no anchors, kcenter, ...).
    which : iterable of str
        Flags to add, without their dashes (``"mid_capacity"``, ``"anchors"``, ``"unbounded"``: the keys of
        :func:`retention_knobs_by_key`, and ``"memory"``, parsed into ``args.memory``, bytes or None, for the
        command to plan with; default :data:`DEFAULT_WHICH`: all but ``unbounded`` and ``memory``).
    frame_policies_only : bool
        Offer only the frame-level policies (:data:`fvkv.policies.FRAME_POLICIES`) for ``--policy``, for
        commands whose host model needs frame slots; otherwise every registered policy.
    helps : dict[str, str], optional
        Help text replacing the shared one for some flags (same keys as ``which``), where a command
        gives a flag a wider meaning (e.g. ``--seed`` also seeding a simulated stream).
    show_defaults : bool
        Append ``(default: ...)`` to each help text, for parsers without ``ArgumentDefaultsHelpFormatter``.

    Returns
    -------
    The parser (or group), for chaining.
    """
    from fvkv.options import RetentionOptions
    from fvkv.policies import FRAME_POLICIES, POLICIES

    defaults = RetentionOptions() if defaults is None else defaults
    if not isinstance(defaults, RetentionOptions):
        raise TypeError(f"defaults must be a RetentionOptions, got {type(defaults).__name__}")
    knobs = retention_knobs_by_key()
    which = tuple(which)
    unknown = sorted(set(which) - set(knobs) - {"memory"})
    if unknown:
        raise ValueError(f"which names unknown retention flags {unknown}; known: {sorted(knobs)}")
    helps = dict(helps or {})
    unknown = sorted(set(helps) - set(which))
    if unknown:
        raise ValueError(f"helps names flags {unknown} that which does not add")
    # --mid-capacity, --unbounded and --memory contradict each other: argparse rejects two on one command line.
    exclusive = "mid_capacity" in which and {"unbounded", "memory"} & set(which)
    capacity = parser.add_mutually_exclusive_group() if exclusive else parser
    for key in which:
        if key == "memory":
            text = helps.get(key, MEMORY_HELP)
            capacity.add_argument("--memory", type=_byte_size, default=None, metavar="BYTES", dest="memory", help=text)
            continue
        spec = knobs[key]
        default = getattr(defaults, spec.name)
        text = helps.get(key, spec.help)
        if show_defaults and not isinstance(default, bool):
            text += " (default: %(default)s)"
        kwargs: dict = {"dest": f"retention_{spec.name}", "default": default, "help": text}
        target = capacity if key in ("mid_capacity", "unbounded") else parser
        if isinstance(default, bool):
            # A switch turns on what is off by default (only such knobs have a flag).
            target.add_argument(spec.flag, action="store_true", **kwargs)
            continue
        if spec.minimum is not None:
            kwargs["type"] = int_at_least(spec.minimum)
        elif spec.choices is not None:
            # --policy offers the registry as it is when the parser is built, not as it was at import.
            kwargs["choices"] = (
                (FRAME_POLICIES if frame_policies_only else POLICIES) if spec.name == "policy" else spec.choices
            )
        else:
            kwargs["type"] = _finite_float
        if spec.metavar is not None:
            kwargs["metavar"] = spec.metavar
        target.add_argument(spec.flag, **kwargs)
    # Fields the command does not expose keep the defaults it was given (an argument group shares its
    # parser's defaults).
    parser.set_defaults(_retention_defaults=defaults)
    return parser


def retention_from_args(args: argparse.Namespace, *, command: str | None = None):
    """The :class:`fvkv.RetentionOptions` named by arguments parsed with :func:`add_retention_arguments`.

    Flags the command does not offer keep the parser's ``defaults``. With ``--unbounded`` the result is
    ``RetentionOptions.unbounded(...)`` (resolve it per stream with ``.for_length(frames)``).

    Raises
    ------
    SystemExit
        When the options contradict each other (e.g. ``--recent`` above ``--mid-capacity``), naming them.
    """
    from fvkv.options import RetentionOptions

    base = getattr(args, "_retention_defaults", None) or RetentionOptions()
    changes = {name[len("retention_") :]: value for name, value in vars(args).items() if name.startswith("retention_")}
    try:
        return base.replace(**changes)
    except (TypeError, ValueError) as err:
        prog = f"fvkv {command or getattr(args, 'command', None) or ''}".strip()
        raise SystemExit(f"{prog}: retention options: {err}") from None


def retention_argv(options, which=DEFAULT_WHICH) -> list[str]:
    """The command line that gives ``options`` back through :func:`add_retention_arguments` (same ``which``).

    For a parent that starts child commands with its own retention (a benchmark's per-mode subprocesses).

    Raises
    ------
    ValueError
        When ``options`` differ from the defaults in a field that ``which`` has no flag for (the child would
        silently run with another retention).
    """
    from fvkv.options import RetentionOptions

    if not isinstance(options, RetentionOptions):
        raise TypeError(f"options must be a RetentionOptions, got {type(options).__name__}")
    knobs = retention_knobs_by_key()
    offered = {knobs[key].name: knobs[key] for key in which}
    default = RetentionOptions()
    argv: list[str] = []
    for name, value in options.to_dict().items():
        spec = offered.get(name)
        if name == "mid_capacity" and options.is_unbounded:
            continue  # --unbounded stands for it (the two flags exclude each other)
        if spec is None:
            if value != getattr(default, name):
                raise ValueError(f"options.{name}={value!r} has no flag among {list(which)}")
        elif isinstance(value, bool):
            argv += [spec.flag] if value else []
        else:
            argv += [spec.flag, str(value)]
    return argv


def retention_label(options) -> str:
    """A short name of ``options`` for tables and logs: ``"M=16"`` plus every field that differs from the default."""
    from fvkv.options import RetentionOptions

    if options.is_unbounded:
        head = "unbounded"
    else:
        head = f"M={options.mid_capacity}"
    default = RetentionOptions().to_dict()
    extras = "".join(
        f" {k}={v}"
        for k, v in options.to_dict().items()
        if k not in ("mid_capacity", "is_unbounded") and v != default[k]
    )
    return head + extras


# ---------------------------------------------------------------------------------------------- device
def _device_text(text: str) -> str:
    if not _DEVICE.match(text):
        raise argparse.ArgumentTypeError(f"must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {text!r}")
    return text


def add_device_argument(parser, *, default: str = "auto", help: str | None = None):
    """Add ``--device`` (``auto`` | ``cpu`` | ``cuda`` | ``cuda:N``); read it back with :func:`resolve_device`."""
    parser.add_argument(
        "--device",
        type=_device_text,
        default=default,
        metavar="DEVICE",
        help=help
        or "'auto' (CUDA if available, the torchrun rank's GPU under torchrun; else the "
        "CPU), 'cpu', 'cuda' or 'cuda:N'",
    )
    return parser


def resolve_device(text: str | None = "auto", *, command: str | None = None):
    """The ``torch.device`` that ``--device`` names.

    Parameters
    ----------
    text : str or None
        ``"auto"`` (or None): ``cuda:$LOCAL_RANK`` (``cuda:0`` outside torchrun) when CUDA is available, else
        the CPU; ``"cpu"``, ``"cuda"`` or ``"cuda:N"``.
    command : str, optional
        The command's name (``"demo"``), to prefix error messages with ``fvkv <command>:``.

    Raises
    ------
    SystemExit
        For a malformed name, or a CUDA device this machine does not have, naming ``--device``.
    """
    import torch

    prefix = f"fvkv {command}: " if command else ""
    text = "auto" if text is None else str(text)
    if not _DEVICE.match(text):
        raise SystemExit(f"{prefix}--device must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {text!r}")
    if text == "auto":
        if torch.cuda.is_available():
            return torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}")
        return torch.device("cpu")
    device = torch.device(text)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise SystemExit(f"{prefix}--device {text}: CUDA is not available on this machine (use cpu or auto)")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise SystemExit(f"{prefix}--device {text}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return device

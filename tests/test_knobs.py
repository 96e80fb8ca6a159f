"""Every retention knob is declared once (on RetentionOptions) and has one spelling and one meaning everywhere."""

from __future__ import annotations

import argparse
import dataclasses
import pickle
import re
from pathlib import Path

import pytest
import torch

from fvkv import FrameKVConfig, RetentionOptions
from fvkv.cli.options import add_retention_arguments, retention_argv, retention_from_args, retention_knobs_by_key
from fvkv.options import retention_fields, retention_knobs

ROOT = Path(__file__).resolve().parents[1]
SHAPES = dict(num_layers=2, num_heads=2, head_dim=4, tokens_per_frame=3)
#: The flat fields a config's to_dict (and so every state dict's fingerprint) has always held.
FLAT_KEYS = {
    *("num_layers", "num_heads", "head_dim", "tokens_per_frame", "batch_size", "dtype"),
    *("mid_capacity", "num_anchors", "keep_first", "recent", "policy", "anchor_gap", "tau_conf", "tau_novel"),
    *("anchor_window", "seed", "backend", "check_finite", "token_per_head", "nonfinite_stats"),
}


def test_every_retention_field_carries_its_knob_and_the_flags_are_unique():
    knobs = retention_knobs()
    assert [k.name for k in knobs] == [f.name for f in dataclasses.fields(RetentionOptions)]
    assert all(k.help for k in knobs)
    flags = [k.flag for k in knobs if k.flag is not None]
    assert len(flags) == len(set(flags))
    assert {k.name: k.flag for k in knobs if k.flag} == {
        "mid_capacity": "--mid-capacity",
        "num_anchors": "--anchors",
        "recent": "--recent",
        "policy": "--policy",
        "anchor_gap": "--anchor-gap",
        "tau_conf": "--tau-conf",
        "tau_novel": "--tau-novel",
        "anchor_window": "--anchor-window",
        "seed": "--seed",
        "backend": "--backend",
        "is_unbounded": "--unbounded",
    }


def test_the_bounds_the_options_check_are_the_knobs():
    for spec in retention_knobs():
        if spec.minimum is not None:
            with pytest.raises(ValueError, match=f"{spec.name} must be >= {spec.minimum}"):
                RetentionOptions(**{spec.name: spec.minimum - 1})
            assert getattr(RetentionOptions(**{spec.name: spec.minimum}), spec.name) == spec.minimum
        if spec.choices is not None:
            with pytest.raises(ValueError, match=f"{spec.name} must be one of"):
                RetentionOptions(**{spec.name: "nope"})


def test_the_config_declares_only_shapes_and_holds_a_retention():
    names = [f.name for f in dataclasses.fields(FrameKVConfig)]
    assert names == ["num_layers", "num_heads", "head_dim", "tokens_per_frame", "batch_size", "dtype", "retention"]
    flat = FrameKVConfig(**SHAPES, mid_capacity=5, num_anchors=1, policy="fifo", seed=3)
    typed = FrameKVConfig(**SHAPES, retention=RetentionOptions(mid_capacity=5, num_anchors=1, policy="fifo", seed=3))
    assert flat == typed and hash(flat) == hash(typed)
    assert flat.retention == RetentionOptions(mid_capacity=5, num_anchors=1, policy="fifo", seed=3)
    for name in retention_fields():
        assert getattr(flat, name) == getattr(flat.retention, name), name
    assert flat.num_slots == 1 + 1 + 5 + 1
    # Flat fields on top of a retention object: the keyword wins, the rest is the object's.
    mixed = FrameKVConfig(**SHAPES, retention=RetentionOptions(mid_capacity=5, policy="fifo"), mid_capacity=7)
    assert (mixed.mid_capacity, mixed.policy) == (7, "fifo")


def test_replace_equality_pickling_and_the_flat_dict_work_as_before():
    cfg = FrameKVConfig(**SHAPES, mid_capacity=4, recent=2, dtype=torch.float32)
    other = cfg.replace(mid_capacity=6, num_heads=4)
    assert (other.mid_capacity, other.recent, other.num_heads, other.dtype) == (6, 2, 4, torch.float32)
    assert dataclasses.replace(cfg, policy="random").policy == "random"
    assert cfg.replace() == cfg and other != cfg
    assert pickle.loads(pickle.dumps(cfg)) == cfg
    d = cfg.to_dict()
    assert set(d) == FLAT_KEYS and d["dtype"] == "float32" and d["mid_capacity"] == 4
    with pytest.raises(ValueError, match="recent must be <= mid_capacity"):
        cfg.replace(recent=5)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.mid_capacity = 3


def test_a_config_pickled_with_flat_fields_loads():
    cfg = FrameKVConfig(**SHAPES, mid_capacity=3, policy="temporal")
    old = FrameKVConfig.__new__(FrameKVConfig)
    flat = {name: getattr(cfg, name) for name in ("num_layers", "num_heads", "head_dim", "tokens_per_frame")}
    flat.update(batch_size=1, dtype=torch.bfloat16, **cfg.retention.cache_fields())
    old.__setstate__(flat)
    assert old == cfg


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"mid_capacity": 0}, ValueError, "mid_capacity must be >= 1"),
        ({"bogus": 1}, TypeError, r"unknown options \['bogus'\]"),
        ({"is_unbounded": True}, TypeError, "is_unbounded"),
        ({"retention": RetentionOptions.unbounded()}, ValueError, "must be bounded"),
        ({"retention": {"mid_capacity": 2}}, TypeError, "retention must be a RetentionOptions"),
        ({"num_heads": 0}, ValueError, "num_heads must be >= 1"),
        ({"dtype": torch.int32}, ValueError, "dtype must be one of"),
    ],
)
def test_config_errors_name_the_argument(kwargs, error, match):
    with pytest.raises(error, match=match):
        FrameKVConfig(**{**SHAPES, **kwargs})


def test_from_retention_takes_shapes_only():
    retention = RetentionOptions(mid_capacity=3, policy="fifo")
    cfg = FrameKVConfig.from_retention(retention, **SHAPES, dtype=torch.float32)
    assert cfg == FrameKVConfig(**SHAPES, dtype=torch.float32, mid_capacity=3, policy="fifo")
    with pytest.raises(TypeError, match=r"\['mid_capacity'\] belong in retention"):
        FrameKVConfig.from_retention(retention, **SHAPES, mid_capacity=4)
    with pytest.raises(ValueError, match="must be bounded"):
        FrameKVConfig.from_retention(RetentionOptions.unbounded(), **SHAPES)


def _parser(**kwargs) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="t", exit_on_error=False)
    add_retention_arguments(p, **kwargs)
    return p


def test_flags_are_built_from_the_knobs():
    knobs = retention_knobs_by_key()
    p = _parser(which=tuple(knobs))
    actions = {a.option_strings[0]: a for a in p._actions if a.option_strings and a.dest.startswith("retention_")}
    assert set(actions) == {spec.flag for spec in knobs.values()}
    for spec in knobs.values():
        action = actions[spec.flag]
        assert action.help.startswith(spec.help) and action.dest == f"retention_{spec.name}"
        assert action.metavar == spec.metavar
        if spec.choices is not None:
            assert tuple(action.choices) == spec.choices
        if spec.minimum is not None:
            with pytest.raises(argparse.ArgumentError, match=f"must be >= {spec.minimum}"):
                p.parse_args([spec.flag, str(spec.minimum - 1)])


def test_retention_argv_gives_the_options_back():
    which = (*retention_knobs_by_key(),)
    for options in (
        RetentionOptions(),
        RetentionOptions(mid_capacity=7, num_anchors=2, recent=3, policy="random", seed=9, tau_conf=0.125),
        RetentionOptions.unbounded(num_anchors=1, backend="torch"),
    ):
        argv = retention_argv(options, which)
        assert retention_from_args(_parser(which=which).parse_args(argv)) == options, argv
    # A field the child has no flag for would silently fall back to its default: refused by name.
    with pytest.raises(ValueError, match="options.num_anchors=2 has no flag"):
        retention_argv(RetentionOptions(num_anchors=2), ("mid_capacity",))


def test_helps_for_a_flag_not_added_is_refused():
    with pytest.raises(ValueError, match=r"helps names flags \['anchors'\]"):
        _parser(which=("mid_capacity",), helps={"anchors": "x"})


def _declared_flags(path: Path) -> set[str]:
    return set(re.findall(r"add_argument\(\s*\"(--[\w-]+)\"", path.read_text()))


def test_no_command_or_benchmark_declares_a_retention_flag_of_its_own():
    """Every retention flag comes from the knobs; the old spellings are gone."""
    knob_flags = {spec.flag for spec in retention_knobs_by_key().values()}
    old = {"--mid", "--M", "--user-M", "--num-anchors"}
    files = [*sorted((ROOT / "benchmarks").glob("*.py")), *sorted((ROOT / "fvkv" / "cli").glob("*.py"))]
    assert files
    for path in files:
        declared = _declared_flags(path)
        if path.name == "drift.py":
            declared.discard("--anchors")  # declared only to refuse it, pointing at --anchors-from-mid
        assert not declared & (knob_flags | old), (path.name, declared & (knob_flags | old))
    for script in sorted((ROOT / "benchmarks").glob("*.sh")):
        text = script.read_text()
        for flag in ("--user-M", "--mid "):
            assert flag not in text, (script.name, flag)

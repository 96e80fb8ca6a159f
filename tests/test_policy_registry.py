"""The policy registry and the cache factory: the policy's storage kind picks the cache, and a new policy needs
nothing but its class and registration to reach the cache, the options, the command line and the invariant tests."""

from __future__ import annotations

import argparse
import re
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

import fvkv
from fvkv import FrameKVCache, FrameKVConfig, RetentionOptions
from fvkv import policies as registry
from fvkv.policies import (
    FRAME,
    TOKEN,
    Candidates,
    MidPolicy,
    check_policy_names,
    policy_names,
    register,
    storage_kind,
    unregister,
)
from fvkv.reference import masked_argbest
from fvkv.token_cache import TokenKVCache
from tests.streams import check_retention_invariants, small_config
from tests.test_cache_steady_state import check_steady_frames_read_nothing_back


@pytest.mark.parametrize("policy", policy_names())
def test_make_cache_builds_the_class_of_the_policy_storage_kind(policy):
    opts = dict(num_anchors=0, recent=0) if storage_kind(policy) == TOKEN else {}
    cfg = small_config(policy=policy, **opts)
    cache = fvkv.make_cache(cfg, "cpu")
    assert type(cache) is {FRAME: FrameKVCache, TOKEN: TokenKVCache}[storage_kind(policy)]
    assert cache.cfg is cfg and cache.device == torch.device("cpu")
    k = torch.randn(cfg.batch_size, cfg.num_heads, cfg.tokens_per_frame, cfg.head_dim)
    k_all, _ = cache.update(k, k, 0)
    assert k_all.shape == (cfg.batch_size, cfg.num_heads, cfg.num_slots * cfg.tokens_per_frame, cfg.head_dim)


def test_storage_kinds_of_the_builtin_policies():
    assert policy_names(FRAME) == ("kcenter", "fifo", "random", "temporal")
    assert policy_names(TOKEN) == ("token_diversity",)
    assert registry.POLICIES == policy_names() == (*registry.FRAME_POLICIES, *registry.TOKEN_POLICIES)


def test_make_cache_rejects_what_is_not_a_config_and_the_wrong_class_names_the_factory():
    with pytest.raises(TypeError, match="cfg must be a FrameKVConfig, got dict"):
        fvkv.make_cache({"policy": "kcenter"}, "cpu")
    token_cfg = small_config(policy="token_diversity")
    with pytest.raises(ValueError, match=r"token-level storage.*make_cache.*TokenKVCache"):
        FrameKVCache(token_cfg)
    with pytest.raises(ValueError, match=r"TokenKVCache needs a token-level policy.*'kcenter'"):
        TokenKVCache(small_config())
    with pytest.raises(ValueError, match=r"policy must be one of \('kcenter'.*got 'nope'"):
        storage_kind("nope")
    with pytest.raises(ValueError, match="storage must be one of"):
        policy_names("tokens")


def test_register_refuses_a_taken_name_or_a_class_of_no_kind_and_leaves_the_registry_as_it_was():
    before = policy_names()

    class Again(MidPolicy):
        name = "fifo"

        def evict(self, c):
            raise AssertionError

    with pytest.raises(ValueError, match="registered twice"):
        register(Again)
    with pytest.raises(TypeError, match="MidPolicy or TokenPolicy subclass"):
        register(int)
    with pytest.raises(TypeError, match="policies must be a list of policy names, got the string 'fifo'"):
        check_policy_names("fifo")
    with pytest.raises(ValueError, match=r"policies \['nope'\] are not among"):
        check_policy_names(["kcenter", "nope"])
    with pytest.raises(ValueError, match="twice"):
        check_policy_names(["fifo", "fifo"])
    with pytest.raises(ValueError, match="got 'nope'"):
        unregister("nope")
    assert policy_names() == before


@dataclass
class NewestButOnePolicy(MidPolicy):
    """A toy rule for the registry test: evict the newest evictable candidate (the recent reserve aside)."""

    name = "newest_but_one"

    def evict(self, c: Candidates) -> torch.Tensor:
        return masked_argbest(c.frame.double(), c.evictable, c.frame)


@pytest.fixture
def toy_policy():
    register(NewestButOnePolicy)
    try:
        yield NewestButOnePolicy.name
    finally:
        unregister(NewestButOnePolicy.name)


def test_a_registered_policy_flows_through_options_factory_cli_and_invariant_checks(toy_policy):
    from fvkv.cli import build_parser
    from fvkv.cli.options import add_retention_arguments

    assert toy_policy in registry.POLICIES and toy_policy in registry.FRAME_POLICIES
    assert RetentionOptions(policy=toy_policy).policy == toy_policy
    # The factory builds a frame cache; without a kernel branch, "auto" runs it on the torch path.
    cache = fvkv.make_cache(small_config(policy=toy_policy, backend="auto"), "cpu")
    assert isinstance(cache, FrameKVCache) and cache.backend == "torch"
    # The command line offers it wherever it offers the registry.
    parser = add_retention_arguments(argparse.ArgumentParser(), frame_policies_only=True)
    assert parser.parse_args(["--policy", toy_policy]).retention_policy == toy_policy
    cli = build_parser()
    assert cli.parse_args(["demo", "--compare", toy_policy]).compare == toy_policy
    assert cli.parse_args(["diagnose", "--policies", "kcenter", toy_policy]).policies == ["kcenter", toy_policy]
    # The checks the registry-parametrised tests run, on the new policy.
    check_retention_invariants(
        FrameKVCache(small_config(policy=toy_policy, num_anchors=1, recent=1, anchor_gap=3, tau_conf=0.0)), frames=30
    )
    check_steady_frames_read_nothing_back(policy=toy_policy)
    # It keeps what its own rule says (M = 3): the newest frame and the oldest mid-term frames.
    cache = FrameKVCache(small_config(policy=toy_policy, batch_size=1))
    check_retention_invariants(cache, frames=10)
    assert cache.frame_ids(0).tolist() == [[0, 1, 2, 9]]  # first, the two oldest mid-term frames, the newest


def test_the_invariant_checks_catch_a_policy_that_evicts_a_protected_frame():
    @dataclass
    class EvictsTheNewest(MidPolicy):
        name = "evicts_the_newest"

        def evict(self, c: Candidates) -> torch.Tensor:
            return c.new_slot  # breaks the contract: the newest frame leaves in the step it arrives

    register(EvictsTheNewest)
    try:
        with pytest.raises(AssertionError, match="the newest"):
            check_retention_invariants(FrameKVCache(small_config(policy=EvictsTheNewest.name)), frames=8)
    finally:
        unregister(EvictsTheNewest.name)
    assert EvictsTheNewest.name not in registry.POLICIES


def test_unregistered_policy_is_gone_everywhere():
    register(NewestButOnePolicy)
    unregister(NewestButOnePolicy.name)
    assert NewestButOnePolicy.name not in registry.POLICIES
    with pytest.raises(ValueError, match="policy must be one of"):
        RetentionOptions(policy=NewestButOnePolicy.name)
    with pytest.raises(ValueError, match="policy must be one of"):
        FrameKVConfig(num_layers=1, num_heads=1, head_dim=2, tokens_per_frame=1, policy=NewestButOnePolicy.name)


def test_adding_a_policy_names_tests_and_files_that_exist():
    """docs/adding-a-policy.md counts the steps by the files and tests it names: each must exist."""
    root = Path(__file__).resolve().parents[1]
    text = (root / "docs" / "adding-a-policy.md").read_text()
    named = re.findall(r"`((?:fvkv|tests|kernels|docs)/[\w/.-]+?\.(?:py|md))(?:::(\w+))?`", text)
    assert len(named) >= 10, named
    for path, test in named:
        assert (root / path).is_file(), path
        if test:
            assert re.search(rf"^def {test}\(", (root / path).read_text(), re.M), f"{path}::{test}"

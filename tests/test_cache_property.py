"""Random sequences of valid and invalid calls against the caches, from a seeded generator (no new dependency).

Each run draws a configuration (layers, streams, heads, capacity, anchors, recent reserve, keep-first, policy,
``nonfinite_stats``; or a token cache with or without per-head selection) and then a few hundred calls:

- valid: ``update`` of a layer not yet updated this frame (layers in any order), ``restart_frame``,
  ``end_frame`` with or without statistics (with NaN in them under ``nonfinite_stats="skip"``), snapshots and
  loads of an earlier snapshot (into the same cache or a fresh one, between frames or mid-frame), ``reset``;
- invalid: ``update`` with a wrong shape, rank, dtype, device or type, a bad layer, a second update of a
  layer, NaN/inf keys; ``end_frame`` before every layer is updated or with bad ``FrameStats`` (wrong shapes,
  dtypes, devices, NaN/inf under ``"raise"``); ``load_state_dict`` of a corrupted state dict (each corruption
  of ``tests/test_reliability.py``); ``tiers``, ``frame_ids`` and the slot accessors with bad layers.

After every invalid call the error names what is wrong and the whole state (state dict tensors and host
fields, the attention mask) is bit-identical to before; after every valid call the selections agree with
the oracle (``tests/oracle.py`` for ``FrameKVCache``, InfiniteVGGT's rule as ``tests/test_token_cache.py``
states it for ``TokenKVCache``), and during warm-up the mask covers exactly the retained frames plus the
one being written. The torch backend runs several seeds; the fused Triton backend runs one shorter sequence
in the interpreter (a child process, as the kernel tests do: see ``tests/test_kernels_harness.py``).
"""

from __future__ import annotations

import copy
import sys

import numpy as np
import torch

try:  # under pytest (tests/ is a package)
    from tests.test_kernels_harness import CaseSet
except ImportError:  # run as a script (the interpreter worker): python tests/test_cache_property.py
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
    from tests.test_kernels_harness import CaseSet

import pytest

from fvkv import FrameKVCache, FrameKVConfig, FrameStats
from fvkv.policies import FRAME, policy_names
from fvkv.token_cache import TokenKVCache
from tests.streams import frame_keys, random_stats
from tests.test_reliability import FRAME_BAD, TOKEN_BAD, SkippingOracle, full_state, same_state
from tests.test_token_cache import _oracle_keep

_ORACLE_OPTS = (
    "mid_capacity",
    "num_anchors",
    "recent",
    "keep_first",
    "policy",
    "anchor_gap",
    "tau_conf",
    "tau_novel",
    "anchor_window",
    "seed",
)


class TokenOracle:
    """InfiniteVGGT's rule, token by token (``tests/test_token_cache.py``'s ``_oracle_keep``), for any keep_first."""

    def __init__(self, cfg: FrameKVConfig):
        self.cfg = cfg
        self.S = cfg.num_heads if cfg.token_per_head else 1
        self.kept = {(l, b, s): [] for l in range(cfg.num_layers) for b in range(cfg.batch_size) for s in range(self.S)}
        self.keys: dict = {}
        self.t = 0

    def step(self, keys: list[np.ndarray], stats=None) -> None:
        cfg, t, N = self.cfg, self.t, self.cfg.tokens_per_frame
        for l in range(cfg.num_layers):
            for b in range(cfg.batch_size):
                for j in range(N):
                    self.keys[(l, b, t, j)] = keys[l][b, :, j]
        if not (cfg.keep_first and t == 0):  # a kept first frame is never a candidate
            budget = cfg.mid_capacity * N
            for (l, b, s), kept in self.kept.items():
                cands = kept + [(t, j) for j in range(N)]
                if len(cands) > budget:
                    local = {c: self.keys[(l, b, *c)] for c in cands}
                    cands = _oracle_keep(cands, local, cfg.token_per_head, cfg.num_heads, budget)[s]
                self.kept[(l, b, s)] = sorted(cands)
        self.t += 1

    def retained(self, l: int, b: int, s: int) -> list[tuple[int, int]]:
        first = [(0, j) for j in range(self.cfg.tokens_per_frame)] if self.cfg.keep_first and self.t > 0 else []
        return sorted(first + self.kept[(l, b, s)])


def _random_config(rng: np.random.Generator, kind: str, backend: str) -> FrameKVConfig:
    pick = lambda *xs: xs[int(rng.integers(len(xs)))]  # noqa: E731
    shapes = dict(
        num_layers=pick(1, 2, 3),
        batch_size=pick(1, 2, 3),
        num_heads=pick(1, 2),
        tokens_per_frame=pick(2, 3),
        head_dim=pick(4, 8),
        dtype=torch.float32,
        backend=backend,
        keep_first=pick(True, False),
    )
    if kind == "token":
        return FrameKVConfig(
            **shapes, policy="token_diversity", mid_capacity=pick(1, 2, 3, 4), token_per_head=pick(True, False)
        )
    M = pick(1, 2, 3, 4, 5)
    return FrameKVConfig(
        **shapes,
        mid_capacity=M,
        recent=int(rng.integers(M + 1)),
        num_anchors=pick(0, 1, 2, 3),
        policy=pick("kcenter", *policy_names(FRAME)),  # k-center, the default, twice as often
        anchor_gap=pick(1, 2, 4),
        tau_conf=pick(0.0, 0.1, 0.3),
        tau_novel=pick(0.0, 0.02),
        anchor_window=pick(3, 5, 8),
        seed=int(rng.integers(2**32)),
        nonfinite_stats=pick("raise", "skip"),
    )


class Driver:
    """One cache under random calls, its oracle, and the caller's view of the frame in progress."""

    def __init__(self, kind: str, cfg: FrameKVConfig, seed: int):
        self.kind, self.cfg = kind, cfg
        self.rng = np.random.default_rng(seed)
        self.cache = self._make()
        self.oracle = self._new_oracle()
        self.keys: dict[int, np.ndarray] = {}  # the last keys written to each layer in this frame
        self.done: set[int] = set()  # layers updated since the last end_frame / restart_frame
        self.snapshots: list = []
        self.counts: dict[str, int] = {}

    # -- construction
    def _make(self):
        return (FrameKVCache if self.kind == "frame" else TokenKVCache)(self.cfg)

    def _new_oracle(self):
        cfg = self.cfg
        if self.kind == "token":
            return TokenOracle(cfg)
        return SkippingOracle(layers=cfg.num_layers, batch=cfg.batch_size, **{k: getattr(cfg, k) for k in _ORACLE_OPTS})

    def _count(self, name: str) -> None:
        self.counts[name] = self.counts.get(name, 0) + 1

    # -- inputs
    def _kv(self):
        cfg = self.cfg
        k = frame_keys(self.rng, 1, cfg.batch_size, cfg.num_heads, cfg.tokens_per_frame, cfg.head_dim)[0]
        return k, torch.from_numpy(self.rng.normal(size=tuple(k.shape))).float()

    def _stats(self, nonfinite: bool = False) -> FrameStats:
        stats = random_stats(self.rng, self.cfg.batch_size)
        if nonfinite:
            field = ("confidence", "image", "pose_enc")[int(self.rng.integers(3))]
            t = getattr(stats, field)
            t.view(t.shape[0], -1)[int(self.rng.integers(t.shape[0])), 0] = (float("nan"), float("inf"))[
                int(self.rng.integers(2))
            ]
        return stats

    # -- checks
    def check_oracle(self) -> None:
        cache, oracle, cfg = self.cache, self.oracle, self.cfg
        for l in range(cfg.num_layers):
            if self.kind == "token":
                tokens = cache.retained_tokens(l)
                for b in range(cfg.batch_size):
                    for s in range(oracle.S):
                        got = sorted(tuple(x) for x in tokens[b, s].tolist() if x[0] >= 0)
                        assert got == oracle.retained(l, b, s), f"frame {oracle.t} layer {l} stream {b} sel {s}"
                continue
            ids, tiers = cache.frame_ids(l), cache.tiers(l)
            frames, codes = cache.slot_frames(l).tolist(), cache.slot_tiers(l).tolist()
            for b in range(cfg.batch_size):
                want = oracle.retained(l, b)
                assert [f for f in ids[b].tolist() if f >= 0] == want, f"frame {oracle.t} layer {l} stream {b}"
                assert tiers["anchors"][b].tolist() == oracle.tiers(l, b)["anchors"]
                held = {f: c for f, c in zip(frames[b], codes[b]) if f >= 0}
                assert held == oracle.tier_codes(l, b), f"frame {oracle.t} layer {l} stream {b}: tiers {held}"

    def check_mask(self) -> None:
        """While the pool fills, the mask covers the retained frames and the one being written, nothing else."""
        mask, cfg, oracle = self.cache.attn_mask(), self.cfg, self.oracle
        if mask is None:
            return
        N = cfg.tokens_per_frame
        for b in range(cfg.batch_size):
            for s in range(mask.shape[1]):
                held = len(oracle.retained(0, b, s)) if self.kind == "token" else len(oracle.retained(0, b)) * N
                assert int(mask[b, s, 0].sum()) == held + N, f"frame {oracle.t}: mask of stream {b}"

    def invalid(self, name: str, call, match: str) -> None:
        before = full_state(self.cache)
        try:
            call()
        except (ValueError, TypeError, RuntimeError) as err:
            assert match in str(err), f"{name}: {err!r} does not name {match!r}"
        else:
            raise AssertionError(f"{name} was accepted")
        assert same_state(before, full_state(self.cache)), f"{name} (frame {self.oracle.t}) changed the cache"
        self._count(name)

    # -- valid calls
    def update(self) -> None:
        left = [l for l in range(self.cfg.num_layers) if l not in self.done]
        l = left[int(self.rng.integers(len(left)))]
        k, v = self._kv()
        k_all, v_all = self.cache.update(k, v, l)
        assert k_all.grad_fn is None and v_all.shape == k_all.shape
        self.keys[l], self.done = k.numpy(), self.done | {l}
        self.check_mask()
        self._count("update")

    def end_frame(self) -> None:
        r = self.rng.random()
        nonfinite = r > 0.85 and self.cfg.nonfinite_stats == "skip"
        stats = None if r < 0.3 else self._stats(nonfinite=nonfinite)
        self.cache.end_frame(stats)
        keys = [self.keys[l] for l in range(self.cfg.num_layers)]
        self.oracle.step(
            keys, None if stats is None else tuple(x.numpy() for x in (stats.confidence, stats.image, stats.pose_enc))
        )
        self.keys, self.done = {}, set()
        self.check_oracle()
        self._count("end_frame" if stats is None else "end_frame+nonfinite stats" if nonfinite else "end_frame+stats")
        if self.cache.is_full:
            self._count("end_frame, pool full")
        if self.kind == "frame" and any(self.oracle.anchors):
            self._count("end_frame, anchors held")
            if nonfinite:
                self._count("end_frame+nonfinite stats, anchors held")

    def snapshot(self) -> None:
        sd = self.cache.state_dict()
        self.snapshots = (self.snapshots + [(sd, copy.deepcopy(self.oracle), dict(self.keys), set(self.done))])[-3:]
        self._count("state_dict")

    def load(self) -> None:
        sd, oracle, keys, done = self.snapshots[int(self.rng.integers(len(self.snapshots)))]
        target = self._make() if self.rng.random() < 0.5 else self.cache
        target.load_state_dict(sd)
        assert same_state(target.state_dict(), sd)
        self.cache, self.oracle, self.keys, self.done = target, copy.deepcopy(oracle), dict(keys), set(done)
        self.check_oracle()
        if self.done:
            self.check_mask()
        self._count("load_state_dict")

    def reset(self) -> None:
        self.cache.reset()
        self.oracle, self.keys, self.done = self._new_oracle(), {}, set()
        self._count("reset")

    def restart(self) -> None:
        self.cache.restart_frame()
        self.done = set()  # every layer is written again; the oracle sees the last keys of each
        self._count("restart_frame")

    # -- invalid calls
    def bad_update(self) -> None:
        cfg, rng = self.cfg, self.rng
        L = cfg.num_layers
        k, v = self._kv()
        left = [l for l in range(L) if l not in self.done]
        any_layer = int(rng.integers(L))
        which = int(rng.integers(9))
        if which == 0:  # a wrong size in one dimension
            dim = int(rng.integers(4))
            shape = list(k.shape)
            shape[dim] += 1
            name = ("key_states", "value_states")[int(rng.integers(2))]
            args = {"key_states": k, "value_states": v, name: torch.randn(shape)}
            self.invalid(
                "update: shape", lambda: self.cache.update(args["key_states"], args["value_states"], any_layer), name
            )
        elif which == 1:
            self.invalid("update: rank", lambda: self.cache.update(k[..., 0], v, any_layer), "key_states")
        elif which == 2:
            bad = (torch.float64, torch.float16, torch.bfloat16, torch.int32)[int(rng.integers(4))]
            self.invalid("update: dtype", lambda: self.cache.update(k, v.to(bad), any_layer), "value_states")
        elif which == 3:
            self.invalid("update: device", lambda: self.cache.update(k.to("meta"), v, any_layer), "key_states")
        elif which == 4:
            self.invalid("update: type", lambda: self.cache.update(k.tolist(), v, any_layer), "key_states")
        elif which == 5:
            layer = (L, -1, 99, -L - 1, True, 1.0, "0", None)[int(rng.integers(8))]
            self.invalid("update: layer", lambda: self.cache.update(k, v, layer), "layer_idx")
        elif which == 6 and self.done:
            layer = sorted(self.done)[int(rng.integers(len(self.done)))]
            self.invalid("update: twice", lambda: self.cache.update(k, v, layer), "twice")
        elif left:
            bad = (k.clone(), v.clone())
            name = int(rng.integers(2))
            bad[name].view(-1)[int(rng.integers(bad[name].numel()))] = (float("nan"), float("inf"))[which % 2]
            self.invalid(
                "update: NaN/inf", lambda: self.cache.update(*bad, left[0]), ("key_states", "value_states")[name]
            )

    def bad_end_frame(self) -> None:
        cfg, rng = self.cfg, self.rng
        B = cfg.batch_size
        s = self._stats()
        f32 = dict(dtype=torch.float32)
        cases = [
            ("stats.confidence", lambda: FrameStats(torch.rand(B + 1, 4), s.image, s.pose_enc)),
            ("stats.confidence", lambda: FrameStats(s.confidence.double(), s.image, s.pose_enc)),
            ("stats.image", lambda: FrameStats(s.confidence, torch.rand(B, 3, 8), s.pose_enc)),
            ("stats.image", lambda: FrameStats(s.confidence, torch.rand(B, 2, 8, 8), s.pose_enc)),
            ("stats.image", lambda: FrameStats(s.confidence, torch.rand(B, 3, 1, 8), s.pose_enc)),
            ("stats.image", lambda: FrameStats(s.confidence, s.image.to("meta"), s.pose_enc)),
            ("stats.pose_enc", lambda: FrameStats(s.confidence, s.image, torch.rand(B, 6, **f32))),
            ("stats.pose_enc", lambda: FrameStats(s.confidence, s.image, s.pose_enc.long())),
            ("stats.pose_enc", lambda: FrameStats(s.confidence, s.image, [[0.0] * 7] * B)),
            ("stats", lambda: {"confidence": s.confidence, "image": s.image, "pose_enc": s.pose_enc}),
        ]
        if cfg.nonfinite_stats == "raise":
            for field in ("confidence", "image", "pose_enc"):
                cases.append((f"stats.{field} contains NaN or inf", lambda field=field: self._poisoned(s, field)))
        if len(self.done) < cfg.num_layers and rng.random() < 0.4:
            self.invalid("end_frame: early", lambda: self.cache.end_frame(None), "before update of layers")
            return
        match, make = cases[int(rng.integers(len(cases)))]
        if len(self.done) < cfg.num_layers:
            match = "before update of layers"  # the earlier check fires first; still nothing may change
        self.invalid(f"end_frame: {match.split()[0]}", lambda: self.cache.end_frame(make()), match)

    def _poisoned(self, stats: FrameStats, field: str) -> FrameStats:
        parts = {
            "confidence": stats.confidence.clone(),
            "image": stats.image.clone(),
            "pose_enc": stats.pose_enc.clone(),
        }
        parts[field].view(-1)[int(self.rng.integers(parts[field].numel()))] = float("nan")
        return FrameStats(**parts)

    def bad_load(self) -> None:
        cases = FRAME_BAD if self.kind == "frame" else TOKEN_BAD
        name, edit = cases[int(self.rng.integers(len(cases)))]
        base = self.snapshots[-1][0] if self.snapshots and self.rng.random() < 0.5 else self.cache.state_dict()
        bad = dict(base)
        edit(bad)
        self.invalid(f"load_state_dict: {name}", lambda: self.cache.load_state_dict(bad), name)

    def bad_accessor(self) -> None:
        L = self.cfg.num_layers
        layer = (L, -1, 99, -L - 1, True, 2.0, None)[int(self.rng.integers(7))]
        names = ("frame_ids", "token_frames") + (
            ("tiers", "slot_frames", "slot_tiers", "write_slots", "slot_occupied")
            if self.kind == "frame"
            else ("retained_tokens",)
        )
        name = names[int(self.rng.integers(len(names)))]
        self.invalid(f"{name}: layer", lambda: getattr(self.cache, name)(layer), "layer_idx")

    # -- the sequence
    def run(self, calls: int) -> dict[str, int]:
        L = self.cfg.num_layers
        for _ in range(calls):
            r = self.rng.random()
            if r < 0.5:  # the stream goes on
                if len(self.done) == L:
                    self.end_frame()
                elif self.done and self.rng.random() < 0.04:
                    self.restart()
                else:
                    self.update()
            elif r < 0.88:
                (self.bad_update, self.bad_end_frame, self.bad_load, self.bad_accessor)[int(self.rng.integers(4))]()
            elif r < 0.93:
                self.snapshot()
            elif r < 0.995:
                if self.snapshots:
                    self.load()
            else:
                self.reset()
        return self.counts


def run_sequence(kind: str, seed: int, calls: int, backend: str = "torch", **fixed) -> dict[str, int]:
    """One random configuration (with the ``fixed`` fields) and ``calls`` random calls; how often each call ran."""
    cfg = _random_config(np.random.default_rng(seed), kind, backend).replace(**fixed)
    counts = Driver(kind, cfg, seed).run(calls)
    assert counts.get("end_frame", 0) + counts.get("end_frame+stats", 0) > 10, (cfg, counts)
    return counts


@pytest.mark.parametrize("seed", range(8))
def test_random_calls_against_the_frame_cache(seed):
    counts = run_sequence("frame", seed, 1500, nonfinite_stats=("raise", "skip")[seed % 2])
    invalid = sum(n for name, n in counts.items() if ":" in name)
    assert invalid > 300 and counts.get("load_state_dict", 0) > 5 and counts.get("end_frame, pool full", 0), counts


@pytest.mark.parametrize("seed", range(4))
def test_random_calls_against_the_token_cache(seed):
    counts = run_sequence("token", 100 + seed, 1000)
    assert sum(n for name, n in counts.items() if ":" in name) > 200 and counts.get("end_frame, pool full", 0), counts


def test_the_sequences_cover_every_call():
    """Across the seeds every kind of call runs (so a change in the weights cannot silently drop one)."""
    counts: dict[str, int] = {}
    for seed in range(8):
        for name, n in run_sequence("frame", seed, 600, nonfinite_stats=("raise", "skip")[seed % 2]).items():
            counts[name] = counts.get(name, 0) + n
    for name in (
        "update",
        "end_frame",
        "end_frame+stats",
        "state_dict",
        "load_state_dict",
        "reset",
        "restart_frame",
        "update: shape",
        "update: rank",
        "update: dtype",
        "update: device",
        "update: type",
        "update: layer",
        "update: twice",
        "update: NaN/inf",
        "end_frame: early",
        "end_frame: stats.image",
        "end_frame: before",
        "tiers: layer",
        "end_frame+nonfinite stats",
        "end_frame, pool full",
        "end_frame, anchors held",
        "end_frame+nonfinite stats, anchors held",
    ):
        assert counts.get(name, 0) > 0, f"{name} never ran: {counts}"
    assert sum(n for name, n in counts.items() if name.startswith("load_state_dict:")) > 20


def _triton_sequence():
    counts = run_sequence("frame", 7, 220, backend="triton")
    assert counts.get("end_frame+stats", 0) > 5, counts


CASES = CaseSet(__file__)
CASES.add_cpu("random-calls-fused-triton-end-frame", _triton_sequence)
test_interpreter, _ = CASES.pytest_tests()

if __name__ == "__main__":
    sys.exit(CASES.main())

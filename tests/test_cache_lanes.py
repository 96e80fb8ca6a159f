"""Lane resets: ``reset(lanes=...)`` restarts some streams of a batched cache and leaves the others untouched.

After lane 1 is reset mid-stream, its selections, tiers, write slots, mask and (attended) K/V must equal
those of a fresh single-lane cache fed the same frames since the reset, and lanes 0 and 2 must equal an
uninterrupted run, bit for bit; on the torch path and on the fused Triton path (interpreter on CPU, in a
child process like the kernel tests).
"""

import sys

import numpy as np
import pytest
import torch

try:  # under pytest (tests/ is a package)
    from tests.test_kernels_harness import CaseSet
except ImportError:  # run as a script: python tests/test_cache_lanes.py
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
    from tests.test_kernels_harness import CaseSet

CASES = CaseSet(__file__)
L, B, H, N, D = 2, 3, 2, 3, 8
BEFORE, AFTER = 6, 9  # frames before and after the reset of lane 1


def _cfg(token=False, **opts):
    from fvkv import FrameKVConfig

    if token:
        opts = {"policy": "token_diversity", "num_anchors": 0, "recent": 0, **opts}
    base = dict(
        num_layers=L, num_heads=H, head_dim=D, tokens_per_frame=N, mid_capacity=3, batch_size=B, dtype=torch.float32
    )
    return FrameKVConfig(**{**base, **opts})


def _make(cfg, batch, device):
    from fvkv import FrameKVCache
    from fvkv.token_cache import TokenKVCache

    cls = TokenKVCache if cfg.policy == "token_diversity" else FrameKVCache
    return cls(cfg.replace(batch_size=batch), device=device)


def _frames(count, device):
    from fvkv.config import FrameStats
    from tests.streams import random_stats

    rng = np.random.default_rng(3)
    gen = torch.Generator().manual_seed(3)
    out = []
    for _ in range(count):
        mean = torch.randn(L, B, 1, 1, D, generator=gen)
        keys = (mean + 0.3 * torch.randn(L, B, H, N, D, generator=gen)).to(device)
        values = torch.randn(L, B, H, N, D, generator=gen).to(device)
        stats = random_stats(rng, B)
        stats = FrameStats(*(x.to(device) for x in (stats.confidence, stats.image, stats.pose_enc)))
        out.append((keys, values, stats))
    return out


def _lane(frame, rows):
    from fvkv.config import FrameStats

    keys, values, stats = frame
    return (
        keys[:, rows],
        values[:, rows],
        FrameStats(*(x[rows] for x in (stats.confidence, stats.image, stats.pose_enc))),
    )


def _step(cache, frame):
    keys, values, stats = frame
    out = [cache.update(keys[l], values[l], l) for l in range(L)]
    mask = cache.attn_mask()
    cache.end_frame(stats if cache.cfg.num_anchors else None)
    return out, mask


def _view(cache, out, mask, rows):
    """What a lane sees: its selection state per layer, its mask, and its K/V where the mask lets attention look."""
    mask = torch.ones(cache._mask.shape, dtype=torch.bool) if mask is None else mask.cpu()
    mask = mask[rows]
    seen = {"mask": mask}
    for l, (k, v) in enumerate(out):
        m = mask[:, :, 0, :, None].expand(-1, H, -1, D)
        seen[f"k{l}"] = torch.where(m, k.cpu()[rows], 0)
        seen[f"v{l}"] = torch.where(m, v.cpu()[rows], 0)
        seen[f"frames{l}"] = cache.token_frames(l).cpu()[rows]
        if hasattr(cache, "slot_tiers"):
            seen[f"tiers{l}"] = cache.slot_tiers(l).cpu()[rows]
            seen[f"write{l}"] = cache.write_slots(l).cpu()[rows]
    return seen


def _assert_same(a, b, what):
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), f"{what}: {key} differs\n{a[key]}\n{b[key]}"


def check_lane_reset(device, backend="torch", form="tensor", token=False, **opts):
    cfg = _cfg(token, backend=backend, **opts)
    frames = _frames(BEFORE + AFTER, device)
    batched, plain, fresh = _make(cfg, B, device), _make(cfg, B, device), _make(cfg, 1, device)
    assert batched.backend == backend
    for t, frame in enumerate(frames):
        if t == BEFORE:
            lanes = torch.tensor([False, True, False], device=device) if form == "tensor" else [1]
            batched.reset(lanes=lanes)
            assert not batched.is_full and batched.frames_seen == BEFORE
        out, mask = _step(batched, frame)
        ref_out, ref_mask = _step(plain, frame)
        _assert_same(
            _view(batched, out, mask, [0, 2]), _view(plain, ref_out, ref_mask, [0, 2]), f"frame {t} lanes 0, 2"
        )
        if t >= BEFORE:
            solo_out, solo_mask = _step(fresh, _lane(frame, [1]))
            _assert_same(_view(batched, out, mask, [1]), _view(fresh, solo_out, solo_mask, [0]), f"frame {t} lane 1")
            for l in range(L):
                assert torch.equal(
                    batched.frame_ids(l)[1:2, : fresh.frame_ids(l).shape[1]].cpu(), fresh.frame_ids(l).cpu()
                )
            if hasattr(batched, "tiers"):
                for name, rows in batched.tiers(0).items():
                    assert torch.equal(rows[1], fresh.tiers(0)[name][0]), name
    steps = batched.state_dict()["step"].tolist()
    assert steps == [BEFORE + AFTER, AFTER, BEFORE + AFTER]
    assert batched.is_full == fresh.is_full
    # The state round-trips: a fresh cache resumes the lane-reset stream.
    resumed = _make(cfg, B, device)
    resumed.load_state_dict(batched.state_dict())
    assert resumed.is_full == batched.is_full


def check_lane_reset_forms_agree(device, backend="torch", token=False):
    cfg = _cfg(token, backend=backend, num_anchors=0 if token else 2)
    frames = _frames(BEFORE + 2, device)
    caches = [_make(cfg, B, device) for _ in range(3)]
    forms = [torch.tensor([False, True, False], device=device), [1], (1,)]
    for t, frame in enumerate(frames):
        for cache, lanes in zip(caches, forms):
            if t == BEFORE:
                cache.reset(lanes=lanes)
            _step(cache, frame)
    sds = [c.state_dict() for c in caches]
    for sd in sds[1:]:
        for key, value in sds[0].items():
            assert torch.equal(value, sd[key]) if isinstance(value, torch.Tensor) else value == sd[key], key


for _backend in ("torch", "triton"):
    CASES.add_cpu(f"lane-reset-{_backend}-tensor", check_lane_reset, device="cpu", backend=_backend, num_anchors=2)
    CASES.add_cpu(f"lane-reset-{_backend}-list", check_lane_reset, device="cpu", backend=_backend, form="list")
    CASES.add_cpu(f"lane-reset-{_backend}-fifo", check_lane_reset, device="cpu", backend=_backend, policy="fifo")
    CASES.add_cpu(f"forms-{_backend}", check_lane_reset_forms_agree, device="cpu", backend=_backend)


@pytest.mark.parametrize("form", ["tensor", "list"])
@pytest.mark.parametrize("opts", [{"num_anchors": 2}, {"num_anchors": 0}, {"recent": 1}], ids=str)
def test_frame_cache_lane_reset_torch(form, opts):
    check_lane_reset("cpu", "torch", form, **opts)


@pytest.mark.parametrize("form", ["tensor", "list"])
@pytest.mark.parametrize("per_head", [False, True])
def test_token_cache_lane_reset(form, per_head):
    check_lane_reset("cpu", "torch", form, token=True, token_per_head=per_head)


@pytest.mark.parametrize("token", [False, True])
def test_lane_reset_forms_agree(token):
    check_lane_reset_forms_agree("cpu", token=token)


def _snapshot(cache):
    sd = cache.state_dict()
    return sd, (cache.frames_seen, cache.is_full, cache._fill_origin, cache.attn_mask())


@pytest.mark.parametrize("token", [False, True])
@pytest.mark.parametrize(
    "lanes, error",
    [
        (torch.tensor([0, 1, 0]), TypeError),
        (torch.tensor([True, False]), ValueError),
        (torch.tensor([[True, False, True]]), ValueError),
        (torch.zeros(3, dtype=torch.bool, device="meta"), ValueError),
        ([3], ValueError),
        ([-1], ValueError),
        ([0, 5], ValueError),
        ([True], TypeError),
        ([1.0], TypeError),
        ("1", TypeError),
        (1, TypeError),
    ],
    ids=repr,
)
def test_invalid_lanes_raise_and_change_nothing(token, lanes, error):
    cache = _make(_cfg(token), B, "cpu")
    for frame in _frames(3, "cpu"):
        _step(cache, frame)
    before, host = _snapshot(cache)
    with pytest.raises(error, match="lanes"):
        cache.reset(lanes=lanes)
    after, host_after = _snapshot(cache)
    assert host[:3] == host_after[:3] and torch.equal(host[3], host_after[3])
    for key, value in before.items():
        assert torch.equal(value, after[key]) if isinstance(value, torch.Tensor) else value == after[key], key


def test_lane_reset_inside_an_open_frame_is_refused():
    cache = _make(_cfg(), B, "cpu")
    keys, values, _ = _frames(1, "cpu")[0]
    cache.update(keys[0], values[0], 0)
    with pytest.raises(RuntimeError, match="open frame"):
        cache.reset(lanes=[1])


def test_empty_lane_list_changes_nothing_and_full_reset_is_unchanged():
    cache = _make(_cfg(num_anchors=0), B, "cpu")
    for frame in _frames(6, "cpu"):
        _step(cache, frame)
    assert cache.is_full
    before, _ = _snapshot(cache)
    cache.reset(lanes=[])
    assert cache.is_full
    after, _ = _snapshot(cache)
    assert all(torch.equal(v, after[k]) if isinstance(v, torch.Tensor) else v == after[k] for k, v in before.items())
    cache.reset()
    fresh = _make(_cfg(num_anchors=0), B, "cpu")
    a, b = cache.state_dict(), fresh.state_dict()
    assert all(torch.equal(v, b[k]) if isinstance(v, torch.Tensor) else v == b[k] for k, v in a.items())


def test_state_dict_with_a_scalar_step_is_refused():
    cache = _make(_cfg(), B, "cpu")
    sd = cache.state_dict()
    sd["step"] = sd["step"][0]
    with pytest.raises(ValueError, match="per-lane"):
        cache.load_state_dict(sd)


test_interpreter, test_gpu = CASES.pytest_tests()

if __name__ == "__main__":
    sys.exit(CASES.main())

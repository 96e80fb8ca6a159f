"""Every threshold and range of the anchor tier and the mid-term policies, at the bound, just below and just above.

The expected decisions are worked out by hand from ``docs/design.md`` (frame i is promoted when
``i - i_last >= G``, ``phi(i) >= tau_conf`` and ``nu(i) >= tau_novel``; confidence and sharpness are min-max
normalised over the last W frames; a bank of more than M candidates evicts one; the ``recent`` newest are never
evicted). The inputs are chosen so that each compared value is exact in float32 (0.5, 1.0, a ratio x / x), so a
test sits *on* the threshold rather than near it, and "just above" is the next float32 (the tier compares in
float32: a Python float closer than that would round onto the bound). Each test fails when its comparison is
turned (``>=`` into ``>``, ``<`` into ``<=``) or its bound moved by one.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fvkv import FrameKVCache, FrameKVConfig, FrameStats
from fvkv.anchors import AnchorTier
from fvkv.policies import FRAME, policy_names

SHAPES = dict(num_layers=2, num_heads=1, head_dim=4, tokens_per_frame=2, dtype=torch.float32)


def _up(x: float) -> float:
    """The next float32 above ``x`` (as a Python float, exact)."""
    return float(np.nextafter(np.float32(x), np.float32(np.inf)))


def _down(x: float) -> float:
    """The next float32 below ``x``."""
    return float(np.nextafter(np.float32(x), np.float32(-np.inf)))


#: The smallest normal float32: "just above 0" without a subnormal that a flush-to-zero compare would read as 0.
TINY = float(np.finfo(np.float32).tiny)


def _axis(i: int) -> list[float]:
    """A pose encoding whose 7-d signature is the unit vector e_i: two different axes are exactly orthogonal."""
    pose = [0.0] * 9
    pose[i] = 1.0
    return pose


_CHECKER = (torch.arange(8)[:, None] + torch.arange(8)[None, :]) % 2


def _image(t: int) -> torch.Tensor:
    """Grayscale checkerboard of contrast (t + 1) / 64: each frame is sharper than every earlier one.

    So the sharpness of the newest frame is the window's maximum, and its min-max normalised value is
    (s - low) / (s - low) = 1 exactly from the second frame on: phi is the normalised confidence alone.
    """
    return (0.25 + (t + 1) / 64 * _CHECKER.float())[None, None]


def _promoted(confs, poses=None, **opts) -> list[int]:
    """Frames the anchor tier promotes, for one stream with these per-frame confidences and poses."""
    opts = {"num_anchors": 8, "anchor_gap": 1, "tau_conf": -1.0, "tau_novel": -1.0, "anchor_window": 32, **opts}
    cfg = FrameKVConfig(mid_capacity=2, **SHAPES, **opts)
    tier = AnchorTier(cfg, torch.device("cpu"))
    poses = poses or [_axis(t % 7) for t in range(len(confs))]
    out = []
    for t, (conf, pose) in enumerate(zip(confs, poses)):
        stats = FrameStats(
            confidence=torch.full((1, 2, 2), float(conf)), image=_image(t), pose_enc=torch.tensor([pose])
        )
        promote, _ = tier.decide(stats, torch.tensor([t]))
        if bool(promote[0]):
            out.append(t)
    return out


# -- anchor_gap: i - i_last >= G -------------------------------------------------------------------------------


@pytest.mark.parametrize("gap,want", [(1, [1, 2, 3, 4, 5, 6, 7, 8, 9]), (3, [3, 6, 9]), (4, [4, 8]), (9, [9])])
def test_anchor_gap_promotes_at_exactly_the_gap(gap, want):
    # Every other condition always holds: frames are promoted at i_last + G exactly, never at G - 1.
    assert _promoted([1.0] * 10, anchor_gap=gap) == want


def test_anchor_gap_counts_from_the_last_promoted_frame_not_the_last_eligible_one():
    # Frame 3 is refused on reliability (confidence 0 is the window's minimum): the gap still counts from 0.
    confs = [1.0, 1.0, 1.0, 0.0, 1.0, 1.0, 1.0, 1.0]
    assert _promoted(confs, anchor_gap=3, tau_conf=0.5) == [4, 7]


# -- tau_conf: phi >= tau_conf -------------------------------------------------------------------------------


@pytest.mark.parametrize("tau,promoted", [(-TINY, True), (0.0, True), (TINY, False)])
def test_tau_conf_at_zero_with_constant_confidence(tau, promoted):
    # Constant confidence: the window's range is 0, so q normalises to 0 and phi = 0 for every frame.
    assert bool(_promoted([2.0] * 6, tau_conf=tau)) is promoted


@pytest.mark.parametrize("tau,promoted", [(_down(0.5), True), (0.5, True), (_up(0.5), False)])
def test_tau_conf_on_an_exact_half(tau, promoted):
    # Window {0, 1, 0.5}: frame 2 has q = (0.5 - 0) / (1 - 0) = 0.5 exactly and s = 1 exactly (sharpest), phi = 0.5.
    # anchor_gap=2 leaves frame 2 the only candidate (frame 1 has q = 1 but comes before the gap).
    assert _promoted([0.0, 1.0, 0.5], anchor_gap=2, tau_conf=tau) == ([2] if promoted else [])


def test_tau_conf_one_is_reached_by_the_window_maximum_only():
    # q = 1 (the window's maximum) and s = 1 give phi = 1 exactly: promoted at tau_conf = 1, not above.
    confs = [0.0, 1.0, 2.0, 0.5, 3.0]
    assert _promoted(confs, tau_conf=1.0) == [1, 2, 4]
    assert _promoted(confs, tau_conf=_up(1.0)) == []


# -- tau_novel: nu >= tau_novel, nu = min over current anchors (first frame included) -------------------------


@pytest.mark.parametrize("tau,promoted", [(_down(1.0), True), (1.0, True), (_up(1.0), False)])
def test_tau_novel_at_one_with_orthogonal_poses(tau, promoted):
    # Frame 0 looks along e0, frame 1 along e1: 1 - <e1, e0> = 1 exactly.
    assert _promoted([1.0, 1.0], [_axis(0), _axis(1)], tau_novel=tau) == ([1] if promoted else [])


@pytest.mark.parametrize("tau,promoted", [(-TINY, True), (0.0, True), (TINY, False)])
def test_tau_novel_at_zero_when_the_camera_does_not_move(tau, promoted):
    # The same pose as the first frame: novelty 1 - <e0, e0> = 0 exactly.
    assert _promoted([1.0, 1.0], [_axis(0), _axis(0)], tau_novel=tau) == ([1] if promoted else [])


def test_novelty_is_the_minimum_over_every_current_anchor_first_frame_included():
    # e0 (first), e1 (promoted), then e0 again: far from the newest anchor, not from the first frame.
    poses = [_axis(0), _axis(1), _axis(0), _axis(2), _axis(1)]
    assert _promoted([1.0] * 5, poses, tau_novel=0.5) == [1, 3]


def test_a_dropped_anchor_no_longer_counts_for_novelty():
    # One historical anchor: e1 (frame 1) is replaced by e2 (frame 2), so e1 is novel again at frame 3.
    poses = [_axis(0), _axis(1), _axis(2), _axis(1)]
    assert _promoted([1.0] * 4, poses, tau_novel=0.5, num_anchors=1) == [1, 2, 3]
    assert _promoted([1.0] * 4, poses, tau_novel=0.5, num_anchors=2) == [1, 2]


# -- anchor_window: min-max over the last W frames -----------------------------------------------------------


@pytest.mark.parametrize("window,want", [(2, [2]), (3, [3]), (4, [])])
def test_anchor_window_holds_exactly_the_last_w_frames(window, want):
    # Frame 3 with W = 3 sees {0, 0.5, 0.5} -> q = 1; a window one frame longer also sees frame 0's 1.0 -> q = 0.5;
    # one frame shorter sees {0.5, 0.5} -> q = 0. Frame 2 sees {1, 0, 0.5} -> 0.5 with W >= 3, {0, 0.5} -> 1 with W = 2.
    assert _promoted([1.0, 0.0, 0.5, 0.5], tau_conf=0.75, anchor_window=window) == want


def test_anchor_window_counts_only_the_frames_seen_so_far():
    # Before the window is full its empty entries are not values: frame 2 sees {2, 1, 1.5} -> q = 0.5, not
    # the (1.5 - 0) / (2 - 0) = 0.75 an empty entry read as 0 would give.
    assert _promoted([2.0, 1.0, 1.5], tau_conf=0.6, anchor_window=4) == []
    assert _promoted([2.0, 1.0, 1.5], tau_conf=0.5, anchor_window=4) == [2]


def test_anchor_window_of_one_normalises_everything_to_zero():
    assert _promoted([0.0, 1.0, 5.0, 2.0], tau_conf=0.0, anchor_window=1) == [1, 2, 3]
    assert _promoted([0.0, 1.0, 5.0, 2.0], tau_conf=1e-6, anchor_window=1) == []


def test_frames_without_statistics_do_not_take_a_window_entry():
    cfg = FrameKVConfig(
        mid_capacity=2, num_anchors=2, anchor_gap=1, tau_conf=0.75, tau_novel=-1.0, anchor_window=3, **SHAPES
    )
    tier = AnchorTier(cfg, torch.device("cpu"))
    got = []
    for t, conf in enumerate([1.0, None, 0.0, None, 0.5, 0.5]):
        stats = None
        if conf is not None:
            stats = FrameStats(torch.full((1, 2, 2), conf), _image(t), torch.tensor([_axis(t % 7)]))
        if bool(tier.decide(stats, torch.tensor([t]))[0][0]):
            got.append(t)
    assert got == [5]  # the 3 frames with statistics before frame 5 are 0.0, 0.5, 0.5: frame 0's 1.0 has left


# -- ranges of the options ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "field,ok,bad",
    [
        ("anchor_gap", 1, 0),
        ("anchor_window", 1, 0),
        ("mid_capacity", 1, 0),
        ("num_anchors", 0, -1),
        ("recent", 0, -1),
        ("seed", 0, -1),
    ],
)
def test_integer_options_accept_their_minimum_and_refuse_one_below(field, ok, bad):
    assert getattr(FrameKVConfig(**SHAPES, **{field: ok}), field) == ok
    assert getattr(FrameKVConfig(**SHAPES, **{field: ok + 1}), field) == ok + 1
    with pytest.raises(ValueError, match=f"{field} must be >= {ok}, got {bad}"):
        FrameKVConfig(**SHAPES, **{field: bad})


def test_recent_may_equal_mid_capacity_and_not_exceed_it():
    assert FrameKVConfig(**SHAPES, mid_capacity=3, recent=3).recent == 3
    assert FrameKVConfig(**SHAPES, mid_capacity=3, recent=2).recent == 2
    with pytest.raises(ValueError, match=r"recent must be <= mid_capacity \(3\), got 4"):
        FrameKVConfig(**SHAPES, mid_capacity=3, recent=4)


def test_seed_is_below_two_to_the_32():
    assert FrameKVConfig(**SHAPES, seed=2**32 - 1).seed == 2**32 - 1
    with pytest.raises(ValueError, match=r"seed must be < 2\*\*32"):
        FrameKVConfig(**SHAPES, seed=2**32)


@pytest.mark.parametrize("field", ["tau_conf", "tau_novel"])
def test_thresholds_take_any_finite_number_and_nothing_else(field):
    for value in (-1e308, -1, 0, 1e308, np.float32(0.5).item()):
        assert getattr(FrameKVConfig(**SHAPES, **{field: value}), field) == value
    for value in (float("inf"), float("-inf"), float("nan"), True, "0.5", None):
        with pytest.raises(ValueError, match=f"{field} must be a finite number"):
            FrameKVConfig(**SHAPES, **{field: value})


# -- the mid-term bank: more than M candidates evict one; the `recent` newest are never evicted ---------------


def _retained(directions, **opts) -> list[list[int]]:
    """Frames retained (layer 0, stream 0) after each frame, each frame's keys all along ``directions[t]``."""
    cfg = FrameKVConfig(**{**SHAPES, "num_layers": 1, "tokens_per_frame": 2, "head_dim": 4}, **opts)
    cache = FrameKVCache(cfg)
    out = []
    for d in directions:
        k = torch.tensor(d, dtype=torch.float32).expand(1, 1, 2, 4).contiguous()
        cache.update(k, k, 0)
        cache.end_frame(None)
        out.append(sorted(cache.frame_ids(0)[0].tolist()))
    return out


E = [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]


@pytest.mark.parametrize("policy", policy_names(FRAME))
@pytest.mark.parametrize("keep_first", [True, False])
def test_the_bank_evicts_only_above_mid_capacity(policy, keep_first):
    M = 3
    got = _retained([E[t % 4] for t in range(7)], mid_capacity=M, policy=policy, keep_first=keep_first)
    first = int(keep_first)
    for t, kept in enumerate(got):
        # below and at M candidates every frame stays; above, exactly one leaves per frame
        assert len(kept) == min(t + 1, M + first), (t, kept)
        assert t in kept  # the newest frame is never the one evicted
    assert got[M - 1 + first] == list(range(M + first))  # at exactly M candidates: nothing evicted yet


# Keys for the reserve test: frame 0 (first, its own slot) e2; frame 1 along e1; frames 2, 3, 4 along e0.
_RESERVE_KEYS = [E[2], E[1], E[0], E[0], E[0]]


@pytest.mark.parametrize(
    "recent,want",
    [
        # Frame 4 arrives with the bank {1, 2, 3}, M = 3: k-center from frame 4 keeps the far frame 1 and,
        # of the frames on top of it (2, 3: distance 0), the older one, unless the reserve holds the newer.
        (0, [0, 1, 2, 4]),
        (1, [0, 1, 2, 4]),
        (2, [0, 1, 3, 4]),  # {3, 4} reserved: 2 goes although it is older
        (3, [0, 2, 3, 4]),  # {2, 3, 4} reserved: frame 1 goes although it is the far one
    ],
)
def test_the_recent_reserve_holds_exactly_the_k_newest(recent, want):
    assert _retained(_RESERVE_KEYS, mid_capacity=3, recent=recent)[-1] == want


def test_the_random_policy_never_evicts_the_frame_just_written():
    # Without the newest-frame reserve (recent=0 still protects 1) the draw would hit the new frame ~1 time in 3.
    for seed in range(4):
        got = _retained([E[t % 4] for t in range(40)], mid_capacity=2, policy="random", seed=seed)
        assert all(t in kept for t, kept in enumerate(got)), seed

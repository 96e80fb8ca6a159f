"""The torch reference ops and their public dispatch in fvkv.ops, on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fvkv import ops, reference


def test_segment_mean_is_normalised_mean_over_heads_and_tokens():
    keys = torch.randn(3, 4, 7, 5, dtype=torch.float64)
    got = ops.segment_mean(keys.float())
    mean = keys.mean(dim=(1, 2))
    want = mean / mean.norm(dim=-1, keepdim=True)
    assert got.dtype == torch.float32 and got.shape == (3, 5)
    torch.testing.assert_close(got.double(), want, rtol=1e-6, atol=1e-6)


def test_zero_segment_has_zero_prototype_and_distance_one():
    keys = torch.zeros(2, 2, 3, 4)
    keys[1] = 1.0
    protos = ops.segment_mean(keys)
    assert torch.equal(protos[0], torch.zeros(4))
    d = ops.cosine_distance(protos[None])
    assert d[0, 0, 1].item() == 1.0 and d[0, 0, 0].item() == 1.0
    assert abs(d[0, 1, 1].item()) < 1e-6


def test_cosine_distance_row_form_matches_matrix():
    a = torch.nn.functional.normalize(torch.randn(4, 9, 6), dim=-1)
    full = ops.cosine_distance(a)
    row = ops.cosine_distance(a, a[:, 3:4])
    torch.testing.assert_close(row[:, :, 0], full[:, :, 3])
    torch.testing.assert_close(full, full.transpose(1, 2))


def test_greedy_kcenter_valid_forced_ties_and_fill():
    # 1-D points on a line: 0, 1, 2, 3, 10 ; distance = |x - y|
    x = torch.tensor([0.0, 1.0, 2.0, 3.0, 10.0])
    dist = (x[:, None] - x[None, :]).abs()[None]
    sel = ops.greedy_kcenter(dist, 3, torch.tensor([0]))
    assert sel.tolist() == [[0, 4, 3]]  # after {0, 10}, 3 is covered worst (distance 3)
    valid = torch.tensor([[True, True, False, True, False]])
    sel = ops.greedy_kcenter(dist, 5, torch.tensor([0]), valid)
    assert sel.tolist() == [[0, 3, 1, -1, -1]]
    forced = torch.tensor([[False, True, False, False, False]])
    sel = ops.greedy_kcenter(dist, 3, torch.tensor([0]), forced=forced)
    assert sel.tolist() == [[0, 1, 4]]
    # from x=2, points 0 and 4 are not tied (2 vs 8), but 1 and 3 are (1 vs 1) once 4 and 0 are in
    sel = ops.greedy_kcenter(dist, 4, torch.tensor([2]), tie_key=torch.tensor([[0, 5, 4, 3, 9]]))
    assert sel.tolist() == [[2, 4, 0, 3]]
    d_tie = torch.tensor([[[0.0, 1.0, 1.0], [1.0, 0.0, 1.0], [1.0, 1.0, 0.0]]])
    assert ops.greedy_kcenter(d_tie, 2, torch.tensor([0]), tie_key=torch.tensor([[0, 7, 3]])).tolist() == [[0, 2]]
    assert ops.greedy_kcenter(d_tie, 2, torch.tensor([0])).tolist() == [[0, 1]]


def test_paged_gather_and_write():
    pool = torch.arange(5 * 2 * 3, dtype=torch.float32).view(5, 2, 3)
    table = torch.tensor([[4, -1], [0, 2]])
    out = ops.paged_gather(pool, table)
    assert out.shape == (2, 2, 2, 3)
    assert torch.equal(out[0, 0], pool[4]) and torch.equal(out[0, 1], torch.zeros(2, 3))
    assert torch.equal(out[1, 1], pool[2])
    src = -torch.ones(1, 2, 2, 3)
    ops.paged_write(pool, torch.tensor([[1, 3]]), src)
    assert torch.equal(pool[1], -torch.ones(2, 3)) and torch.equal(pool[3], -torch.ones(2, 3))
    assert pool[0, 0, 0].item() == 0


@pytest.mark.parametrize(
    ("table", "match"),
    [
        ([[1, 5]], r"table\[0, 1\] = 5 is not a slot index in \[0, 5\)"),
        ([[-1, 2]], r"table\[0, 0\] = -1 is not a slot index in \[0, 5\)"),
        ([[2, 2]], "distinct slot indices"),
    ],
)
def test_paged_write_refuses_a_bad_table_before_writing(table, match):
    pool = torch.arange(5 * 2 * 3, dtype=torch.float32).view(5, 2, 3)
    before = pool.clone()
    with pytest.raises(ValueError, match=match):
        ops.paged_write(pool, torch.tensor(table), -torch.ones(1, 2, 2, 3), backend="torch")
    assert torch.equal(pool, before)


def _dist(G=2, C=4):
    x = torch.nn.functional.normalize(torch.randn(G, C, 3, generator=torch.Generator().manual_seed(0)), dim=-1)
    return (1 - x @ x.transpose(1, 2)).clamp_min(0)


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda a: a.update(start=torch.tensor([0, 4])), r"start\[1\] = 4 is not a candidate index in \[0, 4\)"),
        (lambda a: a.update(start=torch.tensor([-1, 0])), r"start\[0\] = -1 is not a candidate"),
        (lambda a: a["valid"].__setitem__((1, 2), False), r"start\[1\] = 2 indexes an invalid candidate"),
        (lambda a: a["dist"].__setitem__((0, 1, 2), float("nan")), "dist must be finite"),
        (lambda a: a.update(forced=torch.tensor([[0, 0, 0, 0], [0, 0, 0, 1]], dtype=torch.bool)), "not valid"),
        (lambda a: a.update(tie_key=torch.tensor([[0, 1, 2, 3], [5, 5, 6, 7]])), r"tie_key must be distinct .*group 1"),
    ],
)
def test_greedy_kcenter_refuses_values_that_break_its_preconditions(edit, match):
    args = {"dist": _dist(), "start": torch.tensor([0, 2]), "valid": torch.ones(2, 4, dtype=torch.bool)}
    if "forced" in match or "not valid" in match:
        args["valid"][1, 3] = False
    edit(args)
    with pytest.raises(ValueError, match=match):
        ops.greedy_kcenter(args.pop("dist"), 2, args.pop("start"), **args, backend="torch")
    ok = ops.greedy_kcenter(_dist(), 2, torch.tensor([0, 2]), backend="torch")  # the unedited call runs
    assert ok[:, 0].tolist() == [0, 2]


def test_paged_gather_refuses_an_index_that_is_neither_a_slot_nor_minus_one():
    pool = torch.zeros(5, 2)
    for bad in (-2, 5):
        with pytest.raises(ValueError, match=rf"table\[0, 1\] = {bad} is not a slot index in \[0, 5\) or -1"):
            ops.paged_gather(pool, torch.tensor([[0, bad]]), backend="torch")


@pytest.mark.parametrize(
    "call,name",
    [
        (lambda: ops.segment_mean(torch.randn(2, 3, 4)), "keys"),
        (lambda: ops.segment_mean(torch.randint(0, 3, (1, 2, 3, 4))), "keys"),
        (lambda: ops.cosine_distance(torch.randn(2, 3, 4), torch.randn(2, 3, 5)), "b"),
        (lambda: ops.greedy_kcenter(torch.rand(1, 3, 4), 2, torch.tensor([0])), "dist"),
        (lambda: ops.greedy_kcenter(torch.rand(1, 3, 3), 0, torch.tensor([0])), "k"),
        (lambda: ops.greedy_kcenter(torch.rand(1, 3, 3), 2, torch.tensor([0, 1])), "start"),
        (lambda: ops.greedy_kcenter(torch.rand(1, 3, 3), 2, torch.tensor([0]), torch.ones(1, 3)), "valid"),
        (lambda: ops.paged_gather(torch.rand(3, 2), torch.tensor([0, 1])), "table"),
        (lambda: ops.paged_write(torch.rand(3, 2), torch.tensor([[0]]), torch.rand(1, 1, 3)), "src"),
        (lambda: ops.paged_write(torch.rand(3, 2), torch.tensor([[0]]), torch.rand(1, 1, 2).double()), "src"),
    ],
)
def test_ops_reject_bad_input_by_name(call, name):
    with pytest.raises((ValueError, TypeError), match=name):
        call()


def test_reference_kcenter_equals_brute_force_order():
    rng = np.random.default_rng(5)
    for _ in range(20):
        C = int(rng.integers(2, 9))
        d = rng.uniform(size=(C, C))
        d = (d + d.T) / 2
        np.fill_diagonal(d, 0)
        start = int(rng.integers(C))
        k = int(rng.integers(1, C + 1))
        got = reference.greedy_kcenter(torch.from_numpy(d)[None], k, torch.tensor([start]))[0].tolist()
        chosen = [start]
        while len(chosen) < k:
            cover = {c: min(d[c, q] for q in chosen) for c in range(C) if c not in chosen}
            best = max(cover.values())
            chosen.append(min(c for c, m in cover.items() if m == best))
        assert got == chosen

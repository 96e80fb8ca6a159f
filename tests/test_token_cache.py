"""Token-level retention (policy="token_diversity"): budget, first frame, static shape, and a plain oracle."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fvkv import FrameKVConfig, TokenKVCache
from tests.streams import decode_frame, frame_keys, frame_values

L, H, N, D, M = 2, 3, 4, 5, 3


def _oracle_keep(cands: list[tuple[int, int]], keys: dict, per_head: bool, heads: int, budget: int):
    """InfiniteVGGT's rule from its description: keep the `budget` keys least similar to the mean key."""

    def unit(x):
        return x / max(np.linalg.norm(x), 1e-12)

    kept = []
    for h in range(heads if per_head else 1):
        hs = [h] if per_head else list(range(heads))
        scores = {}
        for c in cands:
            per = []
            for hh in hs:
                mean = unit(np.mean([unit(keys[x][hh]) for x in cands], axis=0))
                per.append(float(np.dot(unit(keys[c][hh]), mean)))
            scores[c] = float(np.mean(per))
        kept.append(sorted(sorted(cands, key=lambda c: (scores[c], c))[:budget]))
    return kept


@pytest.mark.parametrize("per_head", [False, True])
@pytest.mark.parametrize("batch", [1, 2])
def test_token_diversity_matches_oracle_and_budget(per_head, batch):
    rng = np.random.default_rng(7)
    cfg = FrameKVConfig(
        num_layers=L,
        num_heads=H,
        head_dim=D,
        tokens_per_frame=N,
        mid_capacity=M,
        batch_size=batch,
        policy="token_diversity",
        token_per_head=per_head,
        dtype=torch.float32,
    )
    cache = TokenKVCache(cfg)
    T = cfg.num_slots * N
    S = H if per_head else 1
    state = {(l, b, s): [] for l in range(L) for b in range(batch) for s in range(S)}
    keys = {}
    for t in range(30):
        ks = frame_keys(rng, L, batch, H, N, D)
        vs = frame_values(t, L, batch, H, N, D)
        for l in range(L):
            k_all, v_all = cache.update(ks[l], vs[l], l)
            assert k_all.shape == (batch, H, T, D)
            mask = cache.attn_mask()
            for b in range(batch):
                for h in range(H):
                    s = h if per_head else 0
                    vals = v_all[b, h, :, 0] if mask is None else v_all[b, h, mask[b, s if per_head else 0, 0], 0]
                    got = sorted(decode_frame(v, l, b) for v in vals.tolist())
                    want = sorted([f for f, _ in state[l, b, s]] + [0] * 0 + [t] * N)
                    first = [0] * N if t > 0 else []
                    assert got == sorted(want + first), f"frame {t} layer {l} stream {b} head {h}"
            for b in range(batch):
                for j in range(N):
                    keys[(l, b, t, j)] = ks[l][b, :, j].numpy()
        cache.end_frame()
        for l in range(L):
            tokens = cache.retained_tokens(l)
            for b in range(batch):
                cands = [(f, j) for f, j in state[(l, b, 0)]] if not per_head else None
                for s in range(S):
                    cands = list(state[l, b, s]) + ([(t, j) for j in range(N)] if t > 0 else [])
                    local = {c: keys[(l, b, c[0], c[1])] for c in cands}
                    if len(cands) > M * N:
                        kept = _oracle_keep(cands, local, per_head, H, M * N)[s if per_head else 0]
                    else:
                        kept = sorted(cands)
                    state[l, b, s] = kept
                    got = sorted(tuple(x) for x in tokens[b, s].tolist() if x[0] > 0)
                    assert got == kept, f"frame {t} layer {l} stream {b} selection {s}"
                    assert sum(1 for x in tokens[b, s].tolist() if x[0] == 0) == N  # first frame kept whole
    assert cache.attn_mask() is None


def test_token_mode_validation():
    with pytest.raises(ValueError, match="num_anchors"):
        FrameKVConfig(
            num_layers=1, num_heads=1, head_dim=2, tokens_per_frame=2, policy="token_diversity", num_anchors=1
        )
    from fvkv import FrameKVCache

    cfg = FrameKVConfig(num_layers=1, num_heads=1, head_dim=2, tokens_per_frame=2, policy="token_diversity")
    with pytest.raises(ValueError, match="TokenKVCache"):
        FrameKVCache(cfg)
    with pytest.raises(ValueError, match="token_diversity"):
        TokenKVCache(cfg.replace(policy="kcenter"))

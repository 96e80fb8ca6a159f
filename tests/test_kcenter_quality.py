"""Greedy k-center: equal to the oracle, and its covering radius within 2x of the brute-force optimum.

Cosine distance d = 1 - cos is not a metric, but sqrt(2 d) is (the chord between unit vectors), and a
monotone transform changes no greedy choice. Gonzalez's bound r_greedy <= 2 r_opt therefore holds in
chord distance, which is what is checked (in d itself the bound is 4x).
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from fvkv import reference
from tests.oracle import kcenter_keep


def _radius(d: np.ndarray, centres) -> float:
    return float(d[:, list(centres)].min(axis=1).max())


@pytest.mark.parametrize("seed", range(40))
def test_greedy_radius_within_twice_optimum_and_equals_oracle(seed):
    rng = np.random.default_rng(seed)
    C = int(rng.integers(2, 11))
    dim = int(rng.integers(2, 6))
    x = rng.normal(size=(C, dim)).astype(np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    protos = torch.from_numpy(x)[None]
    dist = reference.cosine_distance(protos)
    chord = np.sqrt(np.maximum(2.0 * dist[0].double().numpy(), 0.0))
    start = C - 1  # the newest candidate (largest id), as in the cache; the points are random
    for k in range(1, C + 1):
        chosen = reference.greedy_kcenter(dist, k, torch.tensor([start]))[0].tolist()
        assert chosen[0] == start and len(set(chosen)) == k
        optimum = min(_radius(chord, s) for s in itertools.combinations(range(C), k))
        assert _radius(chord, chosen) <= 2.0 * optimum + 1e-6
        # the oracle keeps frames by id: index i is frame i, the start is the newest
        kept = kcenter_keep(list(range(C)), dict(enumerate(x)), start, k, 0)
        assert sorted(kept) == sorted(chosen)


def test_radius_bound_is_not_vacuous():
    # A set where a bad choice is far worse than 2x: greedy must not make it.
    x = np.array([[1, 0], [0.999, 0.0447], [-1, 0], [-0.999, -0.0447]], dtype=np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    dist = reference.cosine_distance(torch.from_numpy(x)[None])
    chosen = reference.greedy_kcenter(dist, 2, torch.tensor([0]))[0].tolist()
    assert sorted(chosen) in ([0, 2], [0, 3])

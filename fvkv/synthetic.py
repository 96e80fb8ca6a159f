"""A simulated long stream with realistic structure: a camera that moves, pauses and revisits places.

Each *place* has its own key direction per layer. A frame's keys point at the place the camera is at
(blended with the next place while it travels), plus token noise, so frames at one place look alike
and frames at different places do not: the structure a frame-level memory has to cover. The route is
an embedded default (12 places on a loop, dwelling at each, then revisiting earlier ones), so the
demo needs no model and no download.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import torch

#: The embedded default route: (place, frames dwelt there); travel legs between stops are generated.
DEFAULT_ROUTE = (
    (0, 30), (1, 10), (2, 10), (3, 40), (4, 10), (5, 10), (6, 30), (7, 10), (8, 10), (9, 40), (10, 10),
    (11, 10), (3, 20), (7, 20), (1, 30), (10, 10), (5, 20), (0, 20), (8, 10), (2, 20),
)


@dataclass(frozen=True)
class SyntheticStreamSpec:
    """Shape and structure of a simulated stream.

    Attributes
    ----------
    frames : int
        Stream length (the route repeats if it is shorter).
    num_layers, num_heads, tokens_per_frame, head_dim : int
        Shape of each frame segment per layer.
    num_places : int
        Distinct places on the route (route entries beyond it wrap around).
    travel_frames : int
        Frames spent travelling between two stops.
    noise : float
        Token noise relative to the place direction.
    seed : int
    """

    frames: int = 800
    num_layers: int = 4
    num_heads: int = 4
    tokens_per_frame: int = 64
    head_dim: int = 32
    num_places: int = 12
    travel_frames: int = 6
    noise: float = 0.6
    seed: int = 0


def place_schedule(spec: SyntheticStreamSpec) -> list[tuple[int, int, float]]:
    """Per frame: (place, next place, blend in [0, 1]) along the default route, ``spec.frames`` long."""
    schedule: list[tuple[int, int, float]] = []
    route = [(p % spec.num_places, n) for p, n in DEFAULT_ROUTE]
    i = 0
    while len(schedule) < spec.frames:
        place, dwell = route[i % len(route)]
        nxt = route[(i + 1) % len(route)][0]
        schedule += [(place, place, 0.0)] * dwell
        schedule += [(place, nxt, (j + 1) / (spec.travel_frames + 1)) for j in range(spec.travel_frames)]
        i += 1
    return schedule[: spec.frames]


def nearest_place(schedule_entry: tuple[int, int, float]) -> int:
    """The place a frame shows most of."""
    place, nxt, blend = schedule_entry
    return nxt if blend > 0.5 else place


class SyntheticStream:
    """Iterator over ``(t, keys, values, place)``: keys/values a list over layers of ``[1, H, N, D]``."""

    def __init__(self, spec: SyntheticStreamSpec, *, device: torch.device | str = "cpu",
                 dtype: torch.dtype = torch.float32):
        self.spec = spec
        self.device = torch.device(device)
        self.dtype = dtype
        self.schedule = place_schedule(spec)
        gen = torch.Generator().manual_seed(spec.seed)
        L, P, D = spec.num_layers, spec.num_places, spec.head_dim
        self._directions = torch.nn.functional.normalize(torch.randn(L, P, D, generator=gen), dim=-1)
        self._gen = gen

    def __len__(self) -> int:
        return self.spec.frames

    def __iter__(self) -> Iterator[tuple[int, list[torch.Tensor], list[torch.Tensor], int]]:
        spec = self.spec
        shape = (1, spec.num_heads, spec.tokens_per_frame, spec.head_dim)
        for t, (place, nxt, blend) in enumerate(self.schedule):
            direction = (1 - blend) * self._directions[:, place] + blend * self._directions[:, nxt]  # [L, D]
            keys, values = [], []
            for l in range(spec.num_layers):
                noise = spec.noise * torch.randn(shape, generator=self._gen)
                keys.append((direction[l].view(1, 1, 1, -1) + noise).to(self.device, self.dtype))
                values.append(torch.randn(shape, generator=self._gen).to(self.device, self.dtype))
            yield t, keys, values, nearest_place((place, nxt, blend))

"""A simulated long stream with realistic structure: a camera that moves, pauses and revisits places.

Each *place* has its own key direction per layer. A frame's keys point at the place the camera is at
(blended with the next place while it travels), plus token noise, so frames at one place look alike
and frames at different places do not: the structure a frame-level memory has to cover. The route is
an embedded default (12 places on a loop, dwelling at each, then revisiting earlier ones), so the
demo needs no model and no download.

:func:`compare_policies` streams it through two caches of one budget (what ``fvkv demo`` shows) and
:func:`write_comparison` writes the result as CSV, JSON and a PNG plot.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import torch

#: The embedded default route: (place, frames dwelt there); travel legs between stops are generated.
DEFAULT_ROUTE = (
    (0, 30),
    (1, 10),
    (2, 10),
    (3, 40),
    (4, 10),
    (5, 10),
    (6, 30),
    (7, 10),
    (8, 10),
    (9, 40),
    (10, 10),
    (11, 10),
    (3, 20),
    (7, 20),
    (1, 30),
    (10, 10),
    (5, 20),
    (0, 20),
    (8, 10),
    (2, 20),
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

    def __init__(
        self, spec: SyntheticStreamSpec, *, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32
    ):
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


# ---------------------------------------------------------------------------------------------- policy comparison
@dataclass
class PolicyComparison:
    """What :func:`compare_policies` measured.

    Attributes
    ----------
    policy, compare : str
        The main cache's policy and the comparison cache's (same budget).
    rows : list[dict]
        One per frame: ``frame, place, ms`` (the main cache's ``update`` of every layer + ``end_frame``),
        ``cache_bytes, unbounded_bytes, places_seen, places_<policy>, places_<compare>, retained``.
    timeline : list[list[int]]
        Frames layer 0 of the main cache retains after each frame.
    summary : dict
        Device, backend, budget, memory, median steady-state cost and coverage of the run.
    """

    policy: str
    compare: str
    rows: list[dict]
    timeline: list[list[int]]
    summary: dict


def _coverage(cache, places: list[int], layer: int = 0) -> int:
    """Distinct places shown by the frames ``layer`` of ``cache`` retains (stream 0)."""
    ids = cache.frame_ids(layer)[0].tolist()
    return len({places[f] for f in ids if f >= 0})


def compare_policies(
    spec: SyntheticStreamSpec,
    retention=None,
    *,
    compare: str = "fifo",
    device: torch.device | str = "cpu",
    progress: bool = False,
) -> PolicyComparison:
    """Stream the simulated route through two caches of one budget and record memory, cost and coverage.

    Parameters
    ----------
    spec : SyntheticStreamSpec
        The stream (its shapes are the caches' shapes).
    retention : fvkv.RetentionOptions, optional
        Budget and policy of the main cache (default ``RetentionOptions()``); the comparison cache is the
        same with ``policy=compare``. Frame-level policies only.
    compare : str
        Policy of the comparison cache.
    device : torch.device or str
        Where the caches run (bf16 on CUDA, fp32 on the CPU).
    progress : bool
        Show a tqdm progress bar.

    Returns
    -------
    PolicyComparison
    """
    import statistics
    import time

    from tqdm import tqdm

    from fvkv.cache import FrameKVCache
    from fvkv.config import FrameKVConfig
    from fvkv.options import resolve_retention

    retention = resolve_retention(retention).for_length(spec.frames)
    device = torch.device(device)
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    base = FrameKVConfig.from_retention(
        retention,
        num_layers=spec.num_layers,
        num_heads=spec.num_heads,
        head_dim=spec.head_dim,
        tokens_per_frame=spec.tokens_per_frame,
        dtype=dtype,
    )
    policy = retention.policy
    main = FrameKVCache(base, device=device)
    other = FrameKVCache(base.replace(policy=compare), device=device)
    stream = SyntheticStream(spec, device=device, dtype=dtype)
    layers = spec.num_layers
    frame_bytes = 2 * layers * spec.num_heads * spec.tokens_per_frame * spec.head_dim * dtype.itemsize

    rows, places, timeline = [], [], []
    for t, keys, values, place in tqdm(stream, total=len(stream), desc="fvkv demo", unit="frame", disable=not progress):
        places.append(place)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        for l in range(layers):
            main.update(keys[l], values[l], l)
        main.end_frame()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        ms = (time.perf_counter() - start) * 1e3
        for l in range(layers):
            other.update(keys[l], values[l], l)
        other.end_frame()
        retained = main.frame_ids(0)[0].tolist()
        timeline.append(retained)
        rows.append(
            {
                "frame": t,
                "place": place,
                "ms": round(ms, 4),
                "cache_bytes": main.nbytes(),
                "unbounded_bytes": (t + 1) * frame_bytes,
                "places_seen": len(set(places)),
                f"places_{policy}": _coverage(main, places),
                f"places_{compare}": _coverage(other, places),
                "retained": " ".join(map(str, retained)),
            }
        )

    # Steady state: once the pool is full (the warm-up frames fill its slots one by one).
    steady = [r["ms"] for r in rows[main.cfg.num_slots :]] or [r["ms"] for r in rows]
    last = rows[-1]
    summary = {
        "device": str(device) if device.type == "cpu" else torch.cuda.get_device_name(device),
        "backend": main.backend,
        "frames": spec.frames,
        "budget_frames": main.cfg.budget_frames,
        "cache_bytes": main.nbytes(),
        "cache_bytes_constant": len({r["cache_bytes"] for r in rows}) == 1,
        "unbounded_bytes_at_end": last["unbounded_bytes"],
        "median_ms_per_frame": statistics.median(steady),
        "places_seen": last["places_seen"],
        f"places_{policy}": last[f"places_{policy}"],
        f"places_{compare}": last[f"places_{compare}"],
        "mean_places": {p: statistics.mean(r[f"places_{p}"] for r in rows) for p in (policy, compare)},
        "retention": retention.to_dict(),
    }
    return PolicyComparison(policy, compare, rows, timeline, summary)


def write_comparison(result: PolicyComparison, out, *, plot: bool = True) -> list:
    """Write ``demo.csv``, ``summary.json`` and (``plot``) ``demo.png`` under ``out``; return their paths."""
    import csv
    from pathlib import Path

    from fvkv._files import open_atomic, write_json

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "demo.csv", out / "summary.json"]
    with open_atomic(written[0], "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(result.rows[0]))
        writer.writeheader()
        writer.writerows(result.rows)
    write_json(written[1], result.summary, indent=2)
    if plot:
        from fvkv.plots import plot_demo

        written.append(out / "demo.png")
        plot_demo(written[2], result.rows, result.timeline, result.policy, result.compare)
    return written

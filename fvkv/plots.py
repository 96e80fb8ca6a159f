"""PNG plots of the demo and diagnostics (matplotlib, Agg backend, imported only when plotting)."""

from __future__ import annotations

from pathlib import Path


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_demo(path: Path, rows: list[dict], timeline: list[list[int]], policy: str, compare: str) -> None:
    """Retained frames over time (layer 0), places covered, and memory over time."""
    plt = _pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(9, 10), constrained_layout=True)
    xs = [t for t, kept in enumerate(timeline) for _ in kept]
    ys = [f for kept in timeline for f in kept]
    axes[0].scatter(xs, ys, s=1.5, c="tab:blue", linewidths=0)
    axes[0].set(title=f"frames retained by layer 0 ({policy})", xlabel="stream frame", ylabel="retained frame")
    t = [r["frame"] for r in rows]
    axes[1].plot(t, [r["places_seen"] for r in rows], "k--", lw=1, label="places seen")
    axes[1].plot(t, [r[f"places_{policy}"] for r in rows], lw=1.5, label=policy)
    axes[1].plot(t, [r[f"places_{compare}"] for r in rows], lw=1.5, label=compare)
    axes[1].set(title="distinct places covered by the retained frames", xlabel="stream frame", ylabel="places")
    axes[1].legend()
    mib = 2.0**20
    axes[2].plot(t, [r["unbounded_bytes"] / mib for r in rows], lw=1.5, label="unbounded cache")
    axes[2].plot(t, [r["cache_bytes"] / mib for r in rows], lw=1.5, label="fvkv pool")
    axes[2].set(title="K/V memory", xlabel="stream frame", ylabel="MiB")
    axes[2].legend()
    fig.savefig(path, dpi=110)
    plt.close(fig)

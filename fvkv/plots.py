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


def plot_policy_series(path: Path, series: dict[str, tuple[list, list]], title: str, ylabel: str,
                       dashed: dict[str, tuple[list, list]] | None = None, dashed_label: str = "") -> None:
    """One line per policy over stream frames (``series[policy] = (frames, values)``); optional dashed
    companions in the same colour (e.g. each policy's bound), labelled ``"<policy> <dashed_label>"``."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9, 4), constrained_layout=True)
    for i, (policy, (xs, ys)) in enumerate(series.items()):
        color = f"C{i}"
        ax.plot(xs, ys, lw=1.3, color=color, label=policy)
        if dashed and policy in dashed:
            ax.plot(*dashed[policy], lw=1, ls="--", color=color, label=f"{policy} {dashed_label}".strip())
    ax.set(title=title, xlabel="stream frame", ylabel=ylabel)
    ax.legend()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_retention_heatmap(path: Path, matrix, policy: str, layer: int) -> None:
    """Retention heatmap: ``matrix[s, f]`` = share of frame f's tokens held after stream step s (0..1)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 6), constrained_layout=True)
    image = ax.imshow(matrix, origin="lower", aspect="auto", cmap="magma", vmin=0.0, vmax=1.0,
                      interpolation="nearest")
    ax.set(title=f"what layer {layer} retains ({policy})", xlabel="retained frame", ylabel="stream frame")
    fig.colorbar(image, ax=ax, label="share of the frame's tokens retained")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_memory(path: Path, frames: list, cache_bytes: dict[str, list], unbounded_bytes: list) -> None:
    """K/V bytes over the stream: each policy's pool against an unbounded cache."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9, 4), constrained_layout=True)
    mib = 2.0**20
    ax.plot(frames, [b / mib for b in unbounded_bytes], "k--", lw=1.3, label="unbounded cache")
    for i, (policy, values) in enumerate(cache_bytes.items()):
        # Equal budgets draw on top of each other: offset the line styles so each stays visible.
        ax.plot(frames, [b / mib for b in values], lw=max(2.5 - 0.6 * i, 0.8), ls=("-", "--", ":")[i % 3], label=policy)
    ax.set(title="K/V memory (global layers)", xlabel="stream frame", ylabel="MiB")
    ax.legend()
    fig.savefig(path, dpi=110)
    plt.close(fig)

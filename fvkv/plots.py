"""PNG plots of the demo and diagnostics (matplotlib, Agg backend, imported only when plotting)."""

from __future__ import annotations

from pathlib import Path

from fvkv._files import save_figure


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
    save_figure(fig, path, dpi=110)
    plt.close(fig)


_STYLES = ("-", "--", "-.", ":")


def _rolling_mean(values: list, width: int) -> list:
    """Centred moving average over ``width`` points (shorter at the ends), NaN-free input assumed."""
    half = width // 2
    out = []
    for i in range(len(values)):
        window = values[max(0, i - half) : i + half + 1]
        out.append(sum(window) / len(window))
    return out


def plot_policy_series(
    path: Path,
    series: dict[str, tuple[list, list]],
    title: str,
    ylabel: str,
    dashed: dict[str, tuple[list, list]] | None = None,
    dashed_label: str = "",
    reference: str | None = None,
    smooth: int = 15,
) -> None:
    """One line per policy over stream frames (``series[policy] = (frames, values)``).

    Optional companions (``dashed``, drawn dotted) in the same colour (e.g. each policy's bound), labelled
    ``"<policy> <dashed_label>"``. With ``reference`` (one of the policies), a second panel shows every other
    policy's difference to it, frame by frame (thin) and as a ``smooth``-frame moving average (bold), on an
    axis of its own: lines that lie on top of each other in the first panel separate there.
    """
    plt = _pyplot()
    if reference is not None and reference not in series:
        raise ValueError(f"reference {reference!r} is not among the plotted policies {list(series)}")
    rows = 2 if reference is not None and len(series) > 1 else 1
    fig, axes = plt.subplots(
        rows,
        1,
        figsize=(9, 4 if rows == 1 else 7),
        constrained_layout=True,
        squeeze=False,
        sharex=True,
        gridspec_kw={"height_ratios": [3, 2][:rows]},
    )
    ax = axes[0, 0]
    for i, (policy, (xs, ys)) in enumerate(series.items()):
        color = f"C{i}"
        # With companions the policies are solid and their companions dotted; without, the styles alternate
        # so that lines lying on top of each other stay distinguishable.
        ax.plot(xs, ys, lw=1.3, color=color, ls="-" if dashed else _STYLES[i % len(_STYLES)], label=policy)
        if dashed and policy in dashed:
            ax.plot(*dashed[policy], lw=1.2, ls=":", color=color, label=f"{policy} {dashed_label}".strip())
    ax.set(title=title, xlabel="" if rows > 1 else "stream frame", ylabel=ylabel)
    ax.legend(fontsize="small", ncol=2 if dashed else 1)
    if rows > 1:
        diff_ax = axes[1, 0]
        ref_x, ref_y = series[reference]
        ref = dict(zip(ref_x, ref_y))
        diff_ax.axhline(0.0, color="k", lw=1, label=f"{reference} (reference)")
        for i, (policy, (xs, ys)) in enumerate(series.items()):
            if policy == reference:
                continue
            pairs = [(x, y - ref[x]) for x, y in zip(xs, ys) if x in ref and y == y and ref[x] == ref[x]]
            if not pairs:
                continue
            dx, dy = zip(*pairs)
            diff_ax.plot(dx, dy, lw=0.6, color=f"C{i}", alpha=0.35)
            diff_ax.plot(
                dx,
                _rolling_mean(list(dy), smooth),
                lw=1.8,
                color=f"C{i}",
                label=f"{policy} - {reference} ({smooth}-frame mean)",
            )
        diff_ax.set(
            xlabel="stream frame",
            ylabel=f"difference to {reference}",
            title=f"difference to {reference}, frame by frame (thin) and smoothed (bold)",
        )
        diff_ax.legend(fontsize="small")
    save_figure(fig, path, dpi=110)
    plt.close(fig)


def plot_drift(
    path: Path,
    panels: list[tuple],
    *,
    styles: dict[str, tuple[str, str]] | None = None,
    log: bool = True,
    floor: float = 0.0,
    suptitle: str = "",
) -> None:
    """Drift curves over stream frames: one panel per measure, one line per policy variant.

    Parameters
    ----------
    path : Path
    panels : list of (title, ylabel, series) or (title, ylabel, series, xlabel)
        ``series[name] = (xs, values)``; NaN values are skipped; ``xlabel`` defaults to "stream frame".
    styles : dict name -> (colour, line style), optional
        E.g. a policy and its ``+anchors`` variant in one colour, solid and dashed.
    log : bool
        Log y axis (errors of different policies span decades, so overlapping lines separate). Zeros (no
        eviction yet) cannot be drawn on it and are left out; a panel with no positive value is linear.
    floor : float
        With ``log``, values below it are left out too (e.g. fp32 rounding before the first eviction).
    suptitle : str
        Wrapped to the figure's width.
    """
    import textwrap

    plt = _pyplot()
    cols = 1 if len(panels) == 1 else 2
    rows = (len(panels) + cols - 1) // cols
    fig, axes = plt.subplots(
        rows, cols, figsize=(9 if cols == 1 else 13, 4 * rows), constrained_layout=True, squeeze=False
    )
    markers = "os^vDP*Xh<>"
    for k, (title, ylabel, series, *rest) in enumerate(panels):
        ax = axes[k // cols, k % cols]
        positive = False
        for i, (name, (xs, ys)) in enumerate(series.items()):
            color, ls = (styles or {}).get(name, (f"C{i}", _STYLES[i % len(_STYLES)]))
            keep = [(x, y) for x, y in zip(xs, ys) if y == y and (not log or (y > 0 and y >= floor))]
            if not keep:
                if any(y == y for y in ys):  # listed, so that a missing line reads as "zero", not "absent"
                    below = f"< {floor:g}" if log and floor > 0 else "0"
                    ax.plot([], [], lw=1.4, color=color, ls=ls, label=f"{name} ({below} at every frame)")
                continue
            positive = True
            px, py = zip(*keep)
            every = max(1, len(px) // 12)
            ax.plot(
                px,
                py,
                lw=1.4,
                color=color,
                ls=ls,
                marker=markers[i % len(markers)],
                markersize=4,
                markevery=every,
                label=name,
            )
        if log and positive:
            ax.set_yscale("log")
        ax.set(title=title, xlabel=rest[0] if rest else "stream frame", ylabel=ylabel)
        ax.grid(True, which="major", alpha=0.3)
        if positive:
            ax.legend(fontsize="small")
        else:
            below = f"below {floor:g}" if log and floor > 0 else "zero"
            ax.text(
                0.5, 0.5, f"{below} at every frame (nothing evicted)", ha="center", va="center", transform=ax.transAxes
            )
    for k in range(len(panels), rows * cols):
        axes[k // cols, k % cols].axis("off")
    if suptitle:
        fig.suptitle(textwrap.fill(suptitle, 100 if cols == 1 else 150), fontsize="medium")
    save_figure(fig, path, dpi=110)
    plt.close(fig)


def plot_retention_heatmap(path: Path, matrix, policy: str, layer: int) -> None:
    """Retention heatmap: ``matrix[s, f]`` = share of frame f's tokens held after stream step s (0..1)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 6), constrained_layout=True)
    image = ax.imshow(matrix, origin="lower", aspect="auto", cmap="magma", vmin=0.0, vmax=1.0, interpolation="nearest")
    ax.set(title=f"what layer {layer} retains ({policy})", xlabel="retained frame", ylabel="stream frame")
    fig.colorbar(image, ax=ax, label="share of the frame's tokens retained")
    save_figure(fig, path, dpi=110)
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
    save_figure(fig, path, dpi=110)
    plt.close(fig)

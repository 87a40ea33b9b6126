"""The PNG plots of ``xrloc eval`` (matplotlib, the ``eval`` extra; imported by ``xrloc eval`` only).

Each plot is drawn from the figures dictionary of :func:`xrloc_core.evaluation.assemble` (CDF
quantiles, maps, series) and written through :func:`xrloc_core.files.write_bytes`. A plot whose
section was not run is skipped. :func:`write_plots` returns the file names written.
"""

from __future__ import annotations

import io
import math
import os
from typing import Any, Callable

import matplotlib

matplotlib.use("Agg")  # files only: never a display

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import LogNorm  # noqa: E402
from matplotlib.ticker import FuncFormatter  # noqa: E402

from xrloc_core.files import write_bytes  # noqa: E402

DPI = 110
CDF_LEVELS = np.linspace(0.0, 1.0, 201)


def _save(fig, out_dir: str, name: str) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    write_bytes(os.path.join(out_dir, name), buf.getvalue())
    return name


def _cdf(ax, leaf: dict | None, label: str, key: str = "cdf_m", **kw) -> None:
    if not leaf or not leaf.get(key):
        return
    q = np.array(leaf[key], dtype=float) * 100.0
    ax.plot(np.maximum(q, 1e-3), CDF_LEVELS[:len(q)], label=label, **kw)


def accuracy_cdf(figs: dict, out_dir: str) -> str | None:
    if "static" not in figs:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for ax, which, title in ((axes[0], "static", "static (paper 7.1: 1.5 / 5.5 cm)"),
                             (axes[1], "moving", "moving (paper 7.2: 2.4 / 5.3 cm)")):
        xr = figs["static"] if which == "static" else figs.get("dynamic")
        _cdf(ax, xr, "XRLoc filter", lw=2, color="C0")
        _cdf(ax, xr, "ideal tracker (bound)", key="bound_cdf_m", ls="--", color="C0")
        for i, (k, lab) in enumerate((("oracle", "XRLoc single blink (grid search)"), ("aoa_linear", "AoA-L"),
                                      ("aoa_diverse", "AoA-D"), ("fusion", "TWR+TDoA+AoA fusion"))):
            d = figs.get(k, {})
            _cdf(ax, d.get("static") if which == "static" else d, lab, color=f"C{i + 1}")
        if which == "moving":
            _cdf(ax, figs.get("walk"), "XRLoc, the project's walk", color="C0", ls=":")
        ax.set_xscale("log")
        ax.set_xlabel("error (cm)")
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("CDF")
    axes[1].legend(fontsize=8, loc="lower right")
    return _save(fig, out_dir, "accuracy_cdf.png")


def _bars(ax, items: list[tuple[str, dict]], title: str) -> None:
    xs = np.arange(len(items))
    med = [d.get("median_cm") or np.nan for _, d in items]
    p90 = [d.get("p90_cm") or np.nan for _, d in items]
    ax.bar(xs, med, color="C0", alpha=0.8, label="median")
    ax.errorbar(xs, med, yerr=[np.zeros(len(med)), np.maximum(np.array(p90) - np.array(med), 0)], fmt="none",
                ecolor="k", capsize=3, lw=1, label="p90")
    for i, (_, d) in enumerate(items):
        if d.get("paper_median_cm") is not None:
            ax.plot(i, d["paper_median_cm"], "rx", ms=8, label="paper" if i == 0 or "paper" not in
                    [h.get_label() for h in ax.lines] else None)
        if d.get("bound_median_cm") is not None:
            ax.plot([i - 0.35, i + 0.35], [d["bound_median_cm"]] * 2, "g--", lw=1.5,
                    label="bound" if "bound" not in [h.get_label() for h in ax.lines] else None)
    ax.set_xticks(xs, [k for k, _ in items], fontsize=8, rotation=20)
    ax.set_yscale("log")
    top = np.nanmax([v for d in (med, p90) for v in d] + [d.get("paper_median_cm") or 0 for _, d in items] + [1.0])
    ax.set_ylim(0.1, top * 1.6)
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.set_title(title, fontsize=10)
    ax.grid(True, axis="y", which="both", alpha=0.3)


def microbenchmarks(figs: dict, out_dir: str) -> str | None:
    panels = []
    if "fused" in figs:
        panels.append(([(n, figs[k]) for k, n in (("fused", "fused"), ("tdoa_only", "TDoA"), ("pdoa_only", "PDoA"))
                        if k in figs], "(a) TDoA / PDoA"))
    if "aperture" in figs:
        panels.append(([(f"{k} m", d) for k, d in figs["aperture"].items()], "(b) aperture"))
    if "antennas" in figs:
        panels.append(([(f"{k}", d) for k, d in figs["antennas"].items()], "(c) antennas"))
    if "layout" in figs:
        panels.append(([(k.replace("co-prime", "cp"), d) for k, d in figs["layout"].items()], "(d) layout"))
    if not panels:
        return None
    fig, axes = plt.subplots(1, len(panels), figsize=(3.3 * len(panels), 3.8))
    axes = np.atleast_1d(axes)
    for ax, (items, title) in zip(axes, panels):
        _bars(ax, items, title)
    axes[0].set_ylabel("error (cm)")
    axes[0].legend(fontsize=7)
    return _save(fig, out_dir, "microbenchmarks.png")


def calibration_cdf(figs: dict, out_dir: str) -> str | None:
    cal = figs.get("calibration")
    if not cal:
        return None
    fig, ax = plt.subplots(figsize=(6, 4))
    for k, lab, c in (("unbiased", "no bias", "C2"), ("with", "calibrated (3 points)", "C0"),
                      ("without", "uncalibrated", "C3")):
        _cdf(ax, cal.get(k), lab, color=c)
    _cdf(ax, cal.get("with"), "ideal tracker (bound)", key="bound_cdf_m", color="C0", ls="--")
    ax.set_xscale("log")
    ax.set_xlabel("error (cm)")
    ax.set_ylabel("CDF")
    ax.set_title("hardware-bias calibration (paper 7.4)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, out_dir, "calibration_cdf.png")


def range_plot(figs: dict, out_dir: str) -> str | None:
    rng = figs.get("range")
    if not rng:
        return None
    rs = [float(r) for r in rng]
    fig, ax = plt.subplots(figsize=(6, 4))
    for cond, c in (("los", "C0"), ("nlos", "C3")):
        med = [rng[r][cond].get("median_cm") or np.nan for r in rng]
        bound = [rng[r][cond].get("tracker_bound_median_cm") or np.nan for r in rng]
        ax.plot(rs, med, "o-", color=c, label=f"{cond.upper()} median")
        ax.plot(rs, bound, "--", color=c, alpha=0.6, label=f"{cond.upper()} ideal tracker")
        paper = [(float(r), rng[r][cond].get("paper_median_cm")) for r in rng if rng[r][cond].get("paper_median_cm")]
        if paper:
            ax.plot(*zip(*paper), "x", color=c, ms=9, label=f"paper {cond.upper()}")
    ax.set_yscale("log")
    ax.set_xlabel("range (m)")
    ax.set_ylabel("error (cm)")
    ax.set_title("range and NLOS (paper 7.1)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, out_dir, "range.png")


HEAT_TITLES = {"twr_diverse": "(a) TWR, anchors at the walls", "twr_linear": "(b) TWR over 1 m",
               "tdoa_linear": "TDoA over 1 m", "aoa_linear": "AoA, 3 pairs over 1 m",
               "fusion": "(c) TWR + TDoA + AoA", "xrloc_oracle": "(d) XRLoc, single blink",
               "xrloc_filter": "XRLoc filter, 30th blink"}


def heatmap(figs: dict, out_dir: str) -> str | None:
    s2 = figs.get("section2")
    if not s2:
        return None
    maps = [(HEAT_TITLES.get(k, k), v.get("map_median_cm"), v.get("median_cm"))
            for k, v in s2["systems"].items()]
    maps.append(("XRLoc single-blink CRLB", s2.get("xrloc_crlb_map_cm"), None))
    xs = np.array(s2["x_m"])
    ys = np.array(s2["y_m"])
    dx = (xs[1] - xs[0]) if len(xs) > 1 else 1.0
    dy = (ys[1] - ys[0]) if len(ys) > 1 else 1.0
    extent = (xs[0] - dx / 2, xs[-1] + dx / 2, ys[0] - dy / 2, ys[-1] + dy / 2)
    cols = 4
    rows = math.ceil(len(maps) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.0 * rows + 0.6), squeeze=False)
    norm = LogNorm(vmin=0.1, vmax=100.0)
    im = None
    for ax, (title, grid, med) in zip(axes.ravel(), maps):
        a = np.array([[np.nan if v is None else v for v in row] for row in grid], dtype=float) if grid else None
        if a is not None:
            im = ax.imshow(np.clip(a, 0.1, 100.0), origin="lower", extent=extent, norm=norm, cmap="viridis")
        ax.set_title(title + (f"\nmedian {med:.1f} cm" if med is not None else ""), fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    for ax in axes.ravel()[len(maps):]:
        ax.axis("off")
    if im is not None:
        fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.8, label="median error (cm)")
    fig.suptitle("median error over the 3 x 3 m room, the module on the bottom wall (paper figure 2)", fontsize=10)
    return _save(fig, out_dir, "heatmap.png")


def mac_plot(figs: dict, out_dir: str) -> str | None:
    mac = figs.get("mac")
    if not mac or "with" not in mac or "without" not in mac:
        return None
    w, wo = mac["with"], mac["without"]
    names = sorted(set(w.get("per_tag_pct", {})) | set(wo.get("per_tag_pct", {})), key=lambda s: (len(s), s))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    xs = np.arange(len(names))
    axes[0].bar(xs - 0.2, [w.get("per_tag_pct", {}).get(n, np.nan) for n in names], 0.4, label="with MAC", color="C0")
    axes[0].bar(xs + 0.2, [wo.get("per_tag_pct", {}).get(n, np.nan) for n in names], 0.4, label="without MAC",
                color="C3")
    axes[0].set_xticks(xs, names, fontsize=8)
    axes[0].set_ylabel("packet success (%)")
    axes[0].set_ylim(0, 105)
    axes[0].axhline(99.5, color="C0", ls=":", lw=1)
    axes[0].axhline(76.0, color="C3", ls=":", lw=1)
    axes[0].set_title("(a) success per tag (paper: > 99.5 % / ~76 %)", fontsize=10)
    axes[0].legend(fontsize=8, loc="lower left")
    pw = w.get("per_tag_over_time_pct") or {}
    pwo = wo.get("per_tag_over_time_pct") or {}
    pt = wo.get("per_tag_pct") or {}
    if pwo and pt:
        best = max(pt, key=pt.get)
        worst = min(pt, key=pt.get)
        bin_s = wo.get("bin_s", 1.0)
        for name, style in ((best, "-"), (worst, "--")):
            for series, lab, c in ((pwo, "without", "C3"), (pw, "with", "C0")):
                vals = series.get(name)
                if vals:
                    t = (np.arange(len(vals)) + 0.5) * bin_s / 60.0
                    v = np.array([np.nan if x is None else x for x in vals], dtype=float)
                    axes[1].plot(t, v, style, color=c, lw=1, label=f"{name} {lab} MAC")
        axes[1].set_title(f"(b) over time: best ({best}) and worst ({worst}) tag without the MAC", fontsize=10)
    axes[1].set_xlabel("simulated time (min)")
    axes[1].set_ylabel("packet success (%)")
    axes[1].set_ylim(0, 105)
    axes[1].legend(fontsize=7, loc="lower left")
    axes[1].grid(True, alpha=0.3)
    return _save(fig, out_dir, "mac.png")


PLOTS: tuple[Callable[[dict, str], str | None], ...] = (accuracy_cdf, microbenchmarks, calibration_cdf, range_plot,
                                                        heatmap, mac_plot)


def write_plots(figs: dict[str, Any], out_dir: str) -> list[str]:
    """Draw every plot whose figures exist; the file names written (in ``out_dir``)."""
    written = []
    for draw in PLOTS:
        name = draw(figs, out_dir)
        if name:
            written.append(name)
    return written

"""The Markdown report of ``xrloc eval``: every figure in a table beside the paper's and the bound.

Tables are plain GitHub pipe tables (one header row, one separator row, then rows with as many
cells as the header); a figure that does not exist is ``-``. :func:`parse_tables` reads them back
(the tests check that every table parses).
"""

from __future__ import annotations

from typing import Any, Iterable, Sequence


def _f(v: Any, nd: int = 2) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, float)):
        return f"{v:.{nd}f}" if isinstance(v, float) else str(v)
    return str(v)


def _pair(a: Any, b: Any, nd: int = 2) -> str:
    """'a / b', or one of them, or '-'."""
    if a is None and b is None:
        return "-"
    return f"{_f(a, nd)} / {_f(b, nd)}"


def _ratio(a: Any, b: Any) -> str:
    if a is None or b is None or b == 0:
        return "-"
    return f"{a / b:.2f}"


def table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
    """A pipe table; every row padded or cut to the header's width."""
    h = list(header)
    lines = ["| " + " | ".join(h) + " |", "|" + "|".join("---" for _ in h) + "|"]
    for r in rows:
        cells = [str(c).replace("|", "/") for c in r][:len(h)]
        cells += ["-"] * (len(h) - len(cells))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def parse_tables(text: str) -> list[list[list[str]]]:
    """Every pipe table of ``text`` as rows of cells (header first, separator left out). Raises
    ValueError for a table whose rows differ in width or that lacks its separator row."""
    tables: list[list[list[str]]] = []
    cur: list[str] = []
    for line in text.splitlines() + [""]:
        if line.startswith("|"):
            cur.append(line)
            continue
        if cur:
            rows = [[c.strip() for c in ln.strip().strip("|").split("|")] for ln in cur]
            if len(rows) < 2 or not all(set(c) <= set("-: ") and c for c in rows[1]):
                raise ValueError(f"table without a separator row: {cur[0]!r}")
            width = len(rows[0])
            if any(len(r) != width for r in rows):
                raise ValueError(f"table rows of different widths under {cur[0]!r}")
            tables.append([rows[0]] + rows[2:])
            cur = []
    return tables


ACC_HEADER = ("case", "median cm", "p90 cm", "> 20 cm %", "paper median / p90", "ideal tracker median / p90",
              "single-blink CRLB median", "median / bound")


def _acc_row(name: str, leaf: dict | None) -> list[str]:
    leaf = leaf or {}
    return [name, _f(leaf.get("median_cm")), _f(leaf.get("p90_cm")), _f(leaf.get("gross_pct")),
            _pair(leaf.get("paper_median_cm"), leaf.get("paper_p90_cm"), 1),
            _pair(leaf.get("tracker_bound_median_cm"), leaf.get("tracker_bound_p90_cm")),
            _f(leaf.get("crlb_median_cm")), _ratio(leaf.get("median_cm"), leaf.get("bound_median_cm"))]


TRAJ_LABELS = {
    "static": "still tags anywhere (0.3 m from the walls)",
    "walk": "the project's walk (random waypoints)",
    "figure_eight": "the project's figure eight",
    "ou_walk": "OU walking, tau 1 s, 1 m/s per axis",
    "circle": "circles 0.5-2 m/s",
    "lemniscate": "lemniscate 0.5-2 m/s",
    "hand_held": "hand-held (drift + 3-9 Hz tremor)",
    "stop_and_go": "stop-and-go",
}


def render(figs: dict[str, Any], plots: Sequence[str] = ()) -> str:
    """The whole report."""
    m = figs.get("meta", {})
    out = [f"# xrloc eval: the paper's evaluation in simulation\n",
           f"{m.get('mode', '?')} run{'' if m.get('scale', 1) == 1 else ' x' + str(m.get('scale'))}, "
           f"{m.get('wall_s', 0):.0f} s on {m.get('workers')} workers ({m.get('cores')} cores; load average "
           f"{_f((m.get('load_average_start') or [None])[0])} at the start, "
           f"{_f((m.get('load_average_end') or [None])[0])} at the end), {m.get('seeds', '')}; array: "
           f"{m.get('config') or 'the paper module (six antennas over 1 m)'}. Produced by `xrloc eval"
           f"{' --quick' if m.get('mode') == 'quick' else ''}`.\n",
           "How to read the tables (docs/eval.md): every figure is a simulation; the paper's figures are its "
           "hardware measurements except those of section 2, which are its own simulation. The *ideal tracker* "
           "is the bound of a filter: a Kalman filter of the true motion fed each blink's Fisher information "
           "(xrloc_core.bound). The *single-blink CRLB* is the bound of one blink on its own, the bound of the "
           "single-blink estimators (the grid-search oracle and the baselines). *median / bound* divides by the "
           "bound of the estimator's own class; 1.00 is as good as physics allows. Errors in cm.\n"]
    if "static" in figs:
        out.append("## 1. Static and moving accuracy (paper 7.1, 7.2)\n")
        out.append("The filter on still tags, on the independent trajectory family (moving: its five moving "
                   "scenarios pooled) and on the project's own generator.\n")
        rows = [_acc_row("**static**: " + TRAJ_LABELS["static"], figs["static"]),
                _acc_row("**moving**: the independent family pooled", figs.get("dynamic"))]
        for k, leaf in figs.get("trajectories", {}).items():
            if k != "static":
                rows.append(_acc_row(TRAJ_LABELS.get(k, k), leaf))
        rows.append(_acc_row("the project's walk and figure eight pooled", figs.get("walk")))
        out.append(table(ACC_HEADER, rows))
        out.append("\nBaselines on the same draws (the same positions; each system with its own noise, section 2's "
                   "Gaussian figures), localized per blink by maximum likelihood over the room; their own bound "
                   "is the single-blink CRLB, the filter's the ideal tracker. The ideal tracker column says what a "
                   "filter on each system could reach.\n")
        hdr = ("system", "static median / p90", "paper static", "moving median / p90", "paper moving",
               "moving: CRLB median", "moving: ideal tracker median", "moving median / own bound")
        rows = []
        xr_s, xr_m = figs.get("static", {}), figs.get("dynamic", {})
        rows.append(["XRLoc filter", _pair(xr_s.get("median_cm"), xr_s.get("p90_cm")), _pair(1.5, 5.5, 1),
                     _pair(xr_m.get("median_cm"), xr_m.get("p90_cm")), _pair(2.4, 5.3, 1),
                     _f(xr_m.get("crlb_median_cm")), _f(xr_m.get("tracker_bound_median_cm")),
                     _ratio(xr_m.get("median_cm"), xr_m.get("bound_median_cm"))])
        for key, label in (("oracle", "XRLoc single blink: brute-force grid search (oracle)"),
                           ("aoa_linear", "AoA-L: three half-wavelength pairs over 1 m"),
                           ("aoa_diverse", "AoA-D: three pairs at three walls"),
                           ("fusion", "TWR + TDoA + AoA fusion (section 2)")):
            mv = figs.get(key, {})
            st = mv.get("static", {})
            rows.append([label, _pair(st.get("median_cm"), st.get("p90_cm")),
                         _pair(st.get("paper_median_cm"), st.get("paper_p90_cm"), 1),
                         _pair(mv.get("median_cm"), mv.get("p90_cm")),
                         _pair(mv.get("paper_median_cm"), mv.get("paper_p90_cm"), 1),
                         _f(mv.get("crlb_median_cm")), _f(mv.get("tracker_bound_median_cm")),
                         _ratio(mv.get("median_cm"), mv.get("bound_median_cm"))])
        out.append(table(hdr, rows))
        out.append(_img(plots, "accuracy_cdf.png", "CDFs of the errors, with the bounds dashed"))
    if "fused" in figs or "tdoa_only" in figs:
        out.append("## 2. TDoA only, PDoA only, fused (paper 7.4)\n")
        out.append("OU walking (tau 1 s, 1 m/s per axis, 100 Hz), the same trajectories and blinks for the three; "
                   "one channel is removed from each blink. The single-channel bound drops the other channel's "
                   "information; PDoA's bound takes its ambiguities as resolved. The paper's TDoA-only figure is "
                   "misprinted (2.4 cm, but 'an order of magnitude' worse than the fusion).\n")
        rows = [_acc_row(n, figs.get(k)) + [_f((figs.get(k) or {}).get("within_5cm_by_blink_5_pct"), 1)]
                for k, n in (("fused", "TDoA + PDoA (fused)"), ("tdoa_only", "TDoA only"), ("pdoa_only", "PDoA only"))]
        out.append(table(ACC_HEADER + ("within 5 cm at blink 5 %",), rows))
        cs = figs.get("cold_starts")
        if cs:
            out.append("\nCold starts of a still tag anywhere in the room (fresh filter, 100 Hz): where TDoA earns "
                       "its place. PDoA alone keeps locking onto phase ambiguities in the large room.\n")
            rows = []
            for room, by in cs.items():
                for ch, r in by.items():
                    rows.append([f"{room} m", {"both": "fused", "tdoa": "TDoA only", "pdoa": "PDoA only"}[ch],
                                 str(r.get("starts")),
                                 " / ".join(_f(r.get(f"within_5cm_at_{b}_pct"), 1) for b in (5, 20, 100)),
                                 " / ".join(_f(r.get(f"median_at_{b}_cm")) for b in (5, 20, 100))])
            out.append(table(("room", "channels", "starts", "within 5 cm at blink 5 / 20 / 100 %",
                              "median at blink 5 / 20 / 100 cm"), rows))
    for group, title, label in (("aperture", "## 3. Aperture (paper 7.4; six antennas)", "{} m"),
                                ("antennas", "## 4. Number of antennas (paper 7.4; the module's aperture)",
                                 "{} antennas"),
                                ("layout", "## 5. Uniform versus co-prime layouts (paper 7.4; 1 m)", "{}")):
        if group in figs:
            out.append(title + "\n")
            if group == "aperture":
                out.append("The OU walks of the TDoA / PDoA table (section 2 of this report), paired run by run. "
                           "The paper's 1.0 m entry is its moving figure.\n")
            if group == "layout":
                out.append("Co-prime arrays (Vaidyanathan and Pal): (3, 4) puts six antennas at 0, 3, 4, 6, 8, 9 "
                           "ninths of the aperture, (2, 3) four at 0, 2, 3, 4 quarters. The paper reports a slight "
                           "degradation from co-prime layouts, without figures.\n")
            rows = [_acc_row(label.format(k), v) for k, v in figs[group].items()]
            out.append(table(ACC_HEADER, rows))
    if "aperture" in figs or "antennas" in figs:
        out.append(_img(plots, "microbenchmarks.png", "microbenchmarks: medians (bars), p90 (whiskers), "
                                                       "paper (crosses), bound (dashes)"))
    if "calibration" in figs:
        out.append("## 6. Hardware-bias calibration (paper 7.4)\n")
        cal = figs["calibration"]
        w = cal.get("with", {})
        out.append("Receivers with hardware biases of the real magnitudes (xrloc_core.sim.bias: a few hundred "
                   "degrees of phase), the same OU walks; *with*: a three-point calibration (300 blinks per point, "
                   f"xrloc_core.calibration) before the walk ({w.get('refused', 0)} of {w.get('runs', 0)} refused "
                   "by the solver and left out); *without*: the filter assumes no bias. The bound knows the bias.\n")
        rows = [_acc_row(n, cal.get(k)) for k, n in (("unbiased", "no bias (reference)"), ("with", "biased, calibrated"),
                                                    ("without", "biased, uncalibrated"))]
        out.append(table(ACC_HEADER, rows))
        out.append(_img(plots, "calibration_cdf.png", "CDFs with and without calibration"))
    if "range" in figs:
        out.append("## 7. Range and NLOS (paper 7.1)\n")
        out.append("Still tags at 1-5 m from the array (within 30 deg of broadside) in a 6 x 6 m room, 10 s at 100 Hz. "
                   "NLOS: the paper's 2.5 cm wooden board 30 cm in front of the module, modelled as its exact excess "
                   "path per receiver (permittivity 2), 6 dB of loss (noise x2) and 10 % of receivers per blink "
                   "taking a reflection for the lost first path (docs/eval.md). The bound knows neither the board "
                   "nor the reflections.\n")
        rows = []
        for r, by in figs["range"].items():
            los, nl = by.get("los", {}), by.get("nlos", {})
            rows.append([f"{r} m", _pair(los.get("median_cm"), los.get("p90_cm")), _f(los.get("paper_median_cm"), 1),
                         _f(los.get("tracker_bound_median_cm")), _f(los.get("crlb_median_cm")),
                         _pair(nl.get("median_cm"), nl.get("p90_cm")), _f(nl.get("paper_median_cm"), 1),
                         _f(nl.get("tracker_bound_median_cm")), _f(nl.get("crlb_median_cm"))])
        out.append(table(("range", "LOS median / p90", "paper LOS", "LOS ideal tracker", "LOS CRLB",
                          "NLOS median / p90", "paper NLOS", "NLOS ideal tracker", "NLOS CRLB"), rows))
        out.append(_img(plots, "range.png", "median error against range"))
    if "section2" in figs:
        s2 = figs["section2"]
        out.append("## 8. Section 2 simulation and the heat map (paper figure 2)\n")
        n_cells = len(s2.get("x_m", [])) * len(s2.get("y_m", []))
        out.append(f"The paper's 3 x 3 m room, {n_cells} cells; per cell single blinks of each system (Gaussian noise "
                   "of section 2: TWR 150 ps, TDoA 140 ps per pair, AoA 1.5 deg; XRLoc 150 ps and 5 deg, no misses "
                   "or NLOS) localized by maximum likelihood over the room, and a fresh XRLoc filter scored at its "
                   "30th blink (its bound: the still tag's ideal tracker after 30 blinks).\n")
        labels = {"twr_diverse": "TWR, six anchors at the walls", "twr_linear": "TWR, six antennas over 1 m",
                  "tdoa_linear": "TDoA, six antennas over 1 m", "aoa_linear": "AoA, three pairs over 1 m",
                  "fusion": "TWR + TDoA + AoA fusion", "xrloc_oracle": "XRLoc single blink (grid search)",
                  "xrloc_filter": "XRLoc filter, 30th blink"}
        rows = []
        for k, leaf in s2.get("systems", {}).items():
            rows.append([labels.get(k, k), _f(leaf.get("median_cm")), _f(leaf.get("p90_cm")),
                         _f(leaf.get("paper_median_cm"), 1), _f(leaf.get("bound_median_cm")),
                         _ratio(leaf.get("median_cm"), leaf.get("bound_median_cm"))])
        out.append(table(("system", "median cm", "p90 cm", "paper median", "bound median", "median / bound"), rows))
        out.append(_img(plots, "heatmap.png", "median error over the room (the paper's figure 2)"))
    if "mac" in figs:
        out.append("## 9. The MAC (paper 7.3)\n")
        out.append("Static tags in simulated time (xrloc_core.sim.controller.mac_study: UWB collisions, the LoRa "
                   "gateway's join rounds and syncs, drifting crystals). Success: a blink heard by a receiver, "
                   "counted once every tag has joined (with the MAC) or from the start (without).\n")
        mac = figs["mac"]
        rows = []
        for label, d in (("10 tags x 100 Hz", mac), ("1000 tags x 1 Hz", mac.get("tags_1000", {}))):
            w, wo = d.get("with", {}), d.get("without", {})
            if not w and not wo:
                continue
            rows.append([label, _f((w.get("duration_s") or 0) / 60, 1),
                         _f(w.get("success_pct")), _pair(w.get("per_tag_min_pct"), w.get("per_tag_max_pct")),
                         _f(w.get("paper_success_pct"), 1), _f(wo.get("success_pct")),
                         _pair(wo.get("per_tag_min_pct"), wo.get("per_tag_max_pct")),
                         _f(wo.get("paper_success_pct"), 1),
                         f"{_f(w.get('joined'))}, {_f(w.get('join_s_max'), 1)} s"])
        out.append(table(("tags", "simulated minutes", "with MAC %", "per tag min / max", "paper with",
                          "without MAC %", "per tag min / max", "paper without", "joined, last join"), rows))
        pt_w = mac.get("with", {}).get("per_tag_pct", {})
        pt_wo = mac.get("without", {}).get("per_tag_pct", {})
        if pt_w or pt_wo:
            out.append("\nPer tag (10 tags x 100 Hz; the paper: 56-87 % without):\n")
            names = sorted(set(pt_w) | set(pt_wo), key=lambda s: (len(s), s))
            out.append(table(("tag", "with MAC %", "without MAC %"),
                             [[n, _f(pt_w.get(n)), _f(pt_wo.get(n))] for n in names]))
        out.append(_img(plots, "mac.png", "success per tag and over time (best and worst tag without the MAC)"))
    if "latency" in figs:
        lat = figs["latency"]
        out.append("## 10. Filter latency (xrloc bench core, paper 3.3)\n")
        out.append("One tag walking, 100 Hz, calibrated-looking bias; measured before the evaluation's pool started. "
                   "The numpy reference (the same update in plain numpy, measured in the same run) is the machine's "
                   "yardstick.\n")
        rows = [["converged update p50 / p99", _pair((lat.get("update_us_p50") or 0) / 1000,
                                                     (lat.get("update_us_p99") or 0) / 1000, 3),
                 f"{lat.get('paper_ms')} ms (12-core CPU)"],
                ["first update (uniform cloud)", _f((lat.get("init_update_us_p50") or 0) / 1000, 3) + " ms",
                 f"{lat.get('init_particles')} particles"],
                ["numpy reference p50 (yardstick)", _f((lat.get("numpy_reference_update_us_p50") or 0) / 1000, 3) + " ms",
                 f"numba {_f(lat.get('speedup_vs_numpy_x'), 1)}x faster"],
                ["throughput", f"{_f(lat.get('updates_per_s'), 0)} updates/s",
                 f"{lat.get('tags')} tags on {lat.get('threads')} threads"],
                ["memory per converged tag", _f(lat.get("memory_per_tag_kb"), 1) + " kB", "-"],
                ["exhaustive 1 mm grid search", "-", "61.2 s per location (paper)"]]
        out.append(table(("figure", "ms (or as given)", "paper / baseline"), rows))
    cpu = m.get("cpu_s")
    if cpu:
        out.append("## Cost of this run\n")
        out.append(f"CPU seconds per section in the pool (wall time {m.get('wall_s', 0):.0f} s, of which "
                   f"{m.get('latency_s', 0):.0f} s for the latency benchmark before the pool):\n")
        out.append(table(("section", "CPU s"), [[k, _f(v, 1)] for k, v in cpu.items()] +
                         [["all", _f(sum(cpu.values()), 1)]]))
    return "\n".join(out)


def _img(plots: Sequence[str], name: str, caption: str) -> str:
    return f"\n![{caption}]({name})\n" if name in plots else ""


def headline(figs: dict[str, Any]) -> list[str]:
    """A few lines for the terminal: the headline figures beside the paper and the bound."""
    lines = []

    def leaf(label: str, d: dict | None) -> None:
        if d:
            lines.append(f"  {label:<22} median {_f(d.get('median_cm'))} cm, p90 {_f(d.get('p90_cm'))} cm "
                         f"(paper {_f(d.get('paper_median_cm'), 1)} / {_f(d.get('paper_p90_cm'), 1)}; bound "
                         f"{_f(d.get('bound_median_cm'))} / {_f(d.get('bound_p90_cm'))})")

    for key, label in (("static", "static"), ("dynamic", "moving"), ("fused", "fused (OU walk)"),
                       ("tdoa_only", "TDoA only"), ("pdoa_only", "PDoA only"), ("aoa_linear", "AoA-L (moving)")):
        leaf(label, figs.get(key))
    for k, d in (figs.get("aperture") or {}).items():
        leaf(f"aperture {k} m", d)
    for k, d in (figs.get("antennas") or {}).items():
        leaf(f"{k} antennas", d)
    for k, d in (figs.get("calibration") or {}).items():
        leaf(f"calibration {k}", d)
    mac = figs.get("mac")
    if mac:
        lines.append(f"  MAC 10 x 100 Hz        with {_f(mac.get('with', {}).get('success_pct'))} %, without "
                     f"{_f(mac.get('without', {}).get('success_pct'))} % (paper > 99.5 / 76)")
    lat = figs.get("latency")
    if lat:
        lines.append(f"  filter update          p50 {_f(lat.get('update_us_p50'), 1)} us, p99 "
                     f"{_f(lat.get('update_us_p99'), 1)} us (numpy reference {_f(lat.get('numpy_reference_update_us_p50'), 0)} us)")
    return lines

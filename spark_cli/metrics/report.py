"""The evaluation report: report.json (everything), report.md (paper-style tables), PNG plots, console table."""

from __future__ import annotations

import json
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from spark_cli.io.atomic import atomic_file  # noqa: E402

PLOTS = {"per_frame": "per_frame_metrics.png", "extrinsics": "extrinsics_error.png", "fps": "fps_vs_cams.png", "depth_cut": "depth_cut_sweep.png"}
NA = "n/a"

# (key, header, format, scale): the main table's columns (format None: the value as text).
MAIN_COLUMNS = [
    ("depth_cut", "cut", None, 1.0),
    ("e_geom_mm2", "E_geom mm²", "{:.2f}", 1.0),
    ("e_geom_rms_mm", "RMS mm", "{:.2f}", 1.0),
    ("e_temp_mm2", "E_temp mm²", "{:.2f}", 1.0),
    ("lag_mm", "moving mm", "{:.2f}", 1.0),
    ("static_acc_median_mm", "static acc mm", "{:.2f}", 1.0),
    ("acc_median_mm", "acc med mm", "{:.2f}", 1.0),
    ("acc_mean_mm", "acc mean mm", "{:.2f}", 1.0),
    ("completeness", "compl %", "{:.1f}", 100.0),
    ("outlier_rate", "outl %", "{:.2f}", 100.0),
    ("p_1cm", "P@1cm", "{:.3f}", 1.0),
    ("r_1cm", "R@1cm", "{:.3f}", 1.0),
    ("f_1cm", "F@1cm", "{:.3f}", 1.0),
    ("p_2cm", "P@2cm", "{:.3f}", 1.0),
    ("r_2cm", "R@2cm", "{:.3f}", 1.0),
    ("f_2cm", "F@2cm", "{:.3f}", 1.0),
    ("points_per_frame", "pts/frame", "{:.0f}", 1.0),
    ("fps_compute", "FPS comp", "{:.1f}", 1.0),
    ("fps_end_to_end", "FPS e2e", "{:.1f}", 1.0),
]

# (title, key of MAIN_COLUMNS[, format if not that column's]): the per-metric tables laid out like the paper.
PAPER_TABLES = [
    ("Multi-view geometric consistency E_geom (mm², Eq. 17; Table IV)", "e_geom_mm2"),
    ("Temporal stability E_temp (mm², Eq. 18; Table V)", "e_temp_mm2", "{:.3f}"),  # Table V: fractions of a mm²
    ("Moving objects: median distance of their points to the current frame's gt dynamic mesh (mm; metrics/lag.py)", "lag_mm"),
    ("Surface accuracy, median distance to gt (mm)", "acc_median_mm"),
    ("Completeness (% of visible gt surface within the completeness distance)", "completeness"),
    ("Outlier rate (% of output points beyond the outlier distance)", "outlier_rate"),
    ("F-score at 1 cm (Tanks and Temples; precision and recall in the main tables)", "f_1cm"),
    ("F-score at 2 cm", "f_2cm"),
    ("Frame rate, compute only (FPS)", "fps_compute"),
    ("Frame rate, end to end incl. reading (FPS)", "fps_end_to_end"),
]


def clean_json(o):
    """JSON-safe: NaN/inf -> null, numpy -> python."""
    if isinstance(o, dict):
        return {str(k): clean_json(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [clean_json(v) for v in o]
    if isinstance(o, np.ndarray):
        return clean_json(o.tolist())
    if isinstance(o, np.generic):
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def fmt(x, spec: str | None = "{:.2f}", scale: float = 1.0) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return NA
    return str(x) if spec is None else spec.format(x * scale)


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|", *("| " + " | ".join(r) + " |" for r in rows)]


def _text_table(header: list[str], rows: list[list[str]]) -> str:
    w = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    line = lambda cells: "  ".join(c.rjust(w[i]) if i else c.ljust(w[i]) for i, c in enumerate(cells))  # noqa: E731
    return "\n".join([line(header), line(["-" * x for x in w]), *(line(r) for r in rows)])


CONSOLE_SKIP = ("e_geom_rms_mm", "acc_mean_mm", "p_2cm", "r_2cm")  # in report.md only (the console table stays readable)


def main_rows(rig: dict, skip: tuple[str, ...] = ()) -> tuple[list[str], list[list[str]]]:
    cols = [c for c in MAIN_COLUMNS if c[0] not in skip and any(c[0] in m for m in rig["methods"].values())]
    header = ["method", *(c[1] for c in cols)]
    rows = [[name, *(fmt(m.get(k), f, s) for k, _, f, s in cols)] for name, m in rig["methods"].items()]
    return header, rows


def band_rows(rig: dict, key: str) -> tuple[list[str], list[list[str]]]:
    """Methods x range bands: 'P / R / F' at tau `key`; the header gives each band's share of the gt surface."""
    labels = rig.get("bands")
    with_bands = {n: m["bands"] for n, m in rig["methods"].items() if m.get("bands")}
    if not labels or not with_bands:
        return [], []
    first = next(iter(with_bands.values()))
    header = ["method", *(f"{b} {labels[b]} (gt {fmt(first[b]['gt_share'], '{:.0f}', 100.0)} %)" for b in labels)]
    rows = [[n, *(" / ".join(fmt(bs[b][f"{x}_{key}"], "{:.3f}") for x in "prf") for b in labels)] for n, bs in with_bands.items()]
    return header, rows


def _frames_text(sw: dict) -> str:
    fr = sw.get("frames", [])
    return ", ".join(str(f) for f in fr) if len(fr) <= 6 else f"{fr[0]}, {fr[1]}, ... {fr[-1]} ({len(fr)})"


def spark_point(rig: dict, key: str) -> str:
    """'SPARK: P 0.890 R 0.216 F 0.348' at tau `key` (the point the sweep compares with), or ''."""
    sp = (rig.get("depth_cut_sweep") or {}).get("spark")
    return f"SPARK: P {fmt(sp.get(f'p_{key}'), '{:.3f}')} R {fmt(sp.get(f'r_{key}'), '{:.3f}')} F {fmt(sp.get(f'f_{key}'), '{:.3f}')}" if sp else ""


def fair_rows(rig: dict, key: str) -> tuple[list[str], list[list[str]]]:
    """Depth-cut sweep summary: per baseline its best F (cut, P, R, F) and its precision at SPARK's recall."""
    sw = rig.get("depth_cut_sweep")
    if not sw:
        return [], []
    header = ["baseline", "best cut", "P", "R", "F"]
    if sw.get("spark"):
        header += [f"P at SPARK's R {fmt(sw['spark'].get(f'r_{key}'), '{:.3f}')}", "F there", "interpolated between cuts"]
    rows = []
    for fam, d in sw["families"].items():
        e = d[key]
        b = e["best"] or {}
        row = [fam, b.get("cut_label", NA), *(fmt(b.get(x), "{:.3f}") for x in "prf")]
        if "at_spark_recall" in e:
            a = e["at_spark_recall"]
            row += [fmt(a.get("precision"), "{:.3f}"), fmt(a.get("f"), "{:.3f}"), " - ".join(a["between"]) if a.get("between") else a.get("reason", NA)]
        rows.append(row)
    return header, rows


def format_main_table(report: dict) -> str:
    """The console summary: one block per rig, methods x metrics."""
    out = []
    for rig in report["rigs"]:
        header, rows = main_rows(rig, CONSOLE_SKIP)
        out.append(f"{rig['name']}: frames {rig['frames'][0]}..{rig['frames'][-1]} ({len(rig['frames'])}), {len(rig['cameras'])} cameras, extrinsics: {rig['extrinsics_source']}")
        out.append(_text_table(header, rows))
        bh, br = band_rows(rig, "1cm")
        if br:
            out.append("by range (depth in the nearest camera that measured it; P / R / F at 1 cm; share of the visible gt surface in the header):")
            out.append(_text_table(bh, br))
        sh, sr = fair_rows(rig, "1cm")
        if sr:
            sw = rig["depth_cut_sweep"]
            out.append(f"depth-cut sweep ({', '.join(sw['cuts'])}; frames {_frames_text(sw)}), 1 cm: each baseline at its best F-score and at SPARK's recall. {spark_point(rig, '1cm')}")
            out.append(_text_table(sh, sr))
        for line in rig["needs_gt"]:
            out.append(f"  not computed: {line}")
        for line in rig.get("notes", []):
            out.append(f"  note: {line}")
        for label, e in rig.get("extrinsics", {}).items():
            out.append(f"  extrinsics {label}: {_ext_cell(e)}")
        for label, e in rig.get("ablation", {}).items():
            out.append(f"  ablation {label}: {_ext_cell(e)}")
    m = report["machine"]
    out.append(f"machine: {m['processor']}, {m['cpu_count']} CPUs, device {m['device']}{' (' + m['gpu'] + ')' if 'gpu' in m else ''}")
    return "\n".join(out)


def _ext_cell(e: dict) -> str:
    """'rot deg / trans mm / stability deg, mm' like the paper's Table I cells (means over cameras and frames)."""
    if "error" in e:
        return f"n/a ({e['error']})"
    miss = f" (not estimated: {', '.join(e['missing_cameras'])})" if e.get("missing_cameras") else ""
    stab = f"{fmt(e['stability_deg']['mean'], '{:.3f}')}° {fmt(e['stability_mm']['mean'], '{:.2f}')} mm"
    if "rot_deg" not in e:
        return f"stability {stab} (no gt: accuracy not computed){miss}"
    return f"{fmt(e['rot_deg']['mean'], '{:.3f}')}° / {fmt(e['trans_mm']['mean'], '{:.1f}')} mm / {stab}{miss}"


def _by_rig_table(report: dict, key: str, spec: str, scale: float) -> list[str]:
    rigs = report["rigs"]
    header = ["Method / Scene", *(r["name"] for r in rigs)]
    rows = [[m, *(fmt(r["methods"].get(m, {}).get(key), spec, scale) for r in rigs)] for m in report["methods"]]
    return _table(header, rows)


def format_markdown(report: dict, plots: dict[str, str]) -> str:
    m = report["machine"]
    L = ["# SPARK evaluation report", "", f"spark {report['spark_version']}, {report['created_utc']}.", ""]
    L.append(f"Machine: {m['processor']}, {m['cpu_count']} CPUs, {m['platform']}; device **{m['device']}**{' (' + m['gpu'] + ')' if 'gpu' in m else ''}; torch {m['torch']}.")
    L.append("Metric definitions, units and masks: docs/metrics.md. n/a = not computable (see notes).")
    ec = report["config"]["eval"]
    L.append(f"Association radius {ec['assoc_radius'] * 1000:g} mm (E_geom), {ec['temp_radius'] * 1000:g} mm (E_temp); outlier > {ec['outlier_dist'] * 1000:g} mm; completeness within {ec['completeness_dist'] * 1000:g} mm; up to {ec['max_points']} output points per frame and method (seed {ec['seed']}).")
    L.append("")
    for rig in report["rigs"]:
        L += [f"## {rig['name']}", "", f"- rig: `{rig['path']}`; frames {rig['frames'][0]}..{rig['frames'][-1]} ({len(rig['frames'])}); cameras {', '.join(rig['cameras'])} (reference {rig['ref_camera']})"]
        L.append(f"- every method fused with: {rig['extrinsics_source']}")
        L.append(f"- E_temp static points: {rig['static_rule']}")
        for line in rig["needs_gt"]:
            L.append(f"- not computed: {line}")
        for line in rig.get("notes", []):
            L.append(f"- note: {line}")
        L.append("")
        header, rows = main_rows(rig)
        L += _table(header, rows) + [""]
        for key in ("1cm", "2cm"):
            bh, br = band_rows(rig, key)
            if br:
                L += [f"Precision / recall / F at {key} by range (depth in the nearest camera that measured it; share of the visible gt surface in the header):", ""] + _table(bh, br) + [""]
        sw = rig.get("depth_cut_sweep")
        if sw:
            L += [f"### Depth-cut sweep, {rig['name']}", "", f"Each baseline run at every cut (readings farther dropped) on frames {_frames_text(sw)}; frame means (SPARK's over the same frames). Fair points: its best F-score, and its precision interpolated at SPARK's recall (docs/metrics.md).", ""]
            for key in sw["taus"]:
                fh, fr = fair_rows(rig, key)
                L += [f"At {key}. {spark_point(rig, key)}", ""] + _table(fh, fr) + [""]
            for fam, d in sw["families"].items():
                L += [f"{fam}:", ""]
                L += _table(["cut", "pts/frame", "P@1cm", "R@1cm", "F@1cm", "P@2cm", "R@2cm", "F@2cm", "compl %", "outl %", "acc med mm"], [
                    [r["cut_label"], fmt(r["points_per_frame"], "{:.0f}"), *(fmt(r.get(f"{x}_{k}"), "{:.3f}") for k in ("1cm", "2cm") for x in "prf"),
                     fmt(r.get("completeness"), "{:.1f}", 100.0), fmt(r.get("outlier_rate"), "{:.2f}", 100.0), fmt(r.get("acc_median_mm"), "{:.2f}")] for r in d["rows"]]) + [""]
    L += ["## Tables laid out like the paper (methods x scene types)", ""]
    column = {key: (spec, scale) for key, _, spec, scale in MAIN_COLUMNS}
    for title, key, *own_spec in PAPER_TABLES:
        spec, scale = column[key]
        L += [f"### {title}", ""] + _by_rig_table(report, key, own_spec[0] if own_spec else spec, scale) + [""]
    rigs = report["rigs"]
    ext_rows = {}
    for r in rigs:
        for label, e in {**r.get("extrinsics", {}), **{f"ablation: {k}": v for k, v in r.get("ablation", {}).items()}}.items():
            ext_rows.setdefault(label, {})[r["name"]] = _ext_cell(e)
    if ext_rows:
        L += ["### Extrinsics: rotation / translation error / stability (Tables I, II)", "", "Relative to the reference camera; mean over the other cameras and the frames. Stability = mean frame-to-frame change of the estimate.", ""]
        L += _table(["Extrinsics / Scene", *(r["name"] for r in rigs)], [[lab, *(cells.get(r["name"], NA) for r in rigs)] for lab, cells in ext_rows.items()]) + [""]
        for r in rigs:
            for label, e in r.get("extrinsics", {}).items():
                if "per_camera" in e:
                    L += [f"Per camera, {r['name']}, {label} (mean / max):", ""]
                    L += _table(["camera", "rot deg", "trans mm"], [[c, f"{fmt(v['rot_deg']['mean'], '{:.3f}')} / {fmt(v['rot_deg']['max'], '{:.3f}')}", f"{fmt(v['trans_mm']['mean'], '{:.1f}')} / {fmt(v['trans_mm']['max'], '{:.1f}')}"] for c, v in e["per_camera"].items()]) + [""]
    for r in rigs:
        sw = r.get("sweep")
        if sw and sw["cams"]:
            L += [f"### Frame rate vs camera count, {r['name']} (Tables VI/VII; compute / end-to-end FPS)", ""]
            ms = list(sw["methods"])
            L += _table(["Cameras / Method", *ms], [[f"{n} cam", *(f"{fmt(sw['methods'][m][k]['fps_compute'], '{:.1f}')} / {fmt(sw['methods'][m][k]['fps_end_to_end'], '{:.1f}')}" for m in ms)] for k, n in enumerate(sw["cams"])]) + [""]
            if sw["skipped"]:
                L += [f"Skipped camera counts {sw['skipped']}: the rig has {len(r['cameras'])} cameras.", ""]
    if plots:
        L += ["## Plots", ""] + [f"![{k}]({v})" for k, v in plots.items()] + [""]
    return "\n".join(L)


def _save(fig, path: Path) -> None:
    with atomic_file(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


def plot_per_frame(report: dict, path: Path) -> None:
    rigs = report["rigs"]
    fig, axes = plt.subplots(2, len(rigs), figsize=(6 * len(rigs), 6.5), squeeze=False, constrained_layout=True)
    for j, r in enumerate(rigs):
        fr = r["frames"]
        for m, res in r["methods"].items():
            pf = res["per_frame"]
            axes[0, j].plot(fr, [np.nan if v is None else v for v in pf["e_geom_mm2"]], marker="o", label=m)
            axes[1, j].plot(fr[1:], [np.nan if v is None else v for v in pf["e_temp_mm2"]], marker="o", label=m)
        axes[0, j].set_title(f"{r['name']}: E_geom per frame")
        axes[0, j].set_ylabel("E_geom (mm²)")
        axes[1, j].set_title(f"{r['name']}: E_temp between frame t-1 and t")
        axes[1, j].set_ylabel("E_temp (mm²)")
        axes[1, j].set_xlabel("frame t")
        for ax in axes[:, j]:
            _auto_log(ax)
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
    _save(fig, path)


def _auto_log(ax) -> None:
    """Log y axis only when the curves span more than two decades (methods can differ by 100x)."""
    ys = np.concatenate([np.asarray(line.get_ydata(), dtype=float) for line in ax.get_lines()] or [np.zeros(0)])
    ys = ys[np.isfinite(ys) & (ys > 0)]
    if len(ys) and ys.max() / ys.min() > 100:
        ax.set_yscale("log")


def plot_extrinsics(report: dict, path: Path) -> bool:
    """Per-camera rotation and translation error over frames, one row per extrinsics source with gt."""
    rows = [(r, label, e) for r in report["rigs"] for label, e in {**r.get("extrinsics", {}), **{f"ablation {k}": v for k, v in r.get("ablation", {}).items()}}.items() if "series_rot_deg" in e and len(e["cameras"]) > 1]
    if not rows:
        return False
    fig, axes = plt.subplots(len(rows), 2, figsize=(12, 2.8 * len(rows)), squeeze=False, constrained_layout=True)
    for k, (r, label, e) in enumerate(rows):
        fr = r["frames"]
        rot, tr = np.asarray(e["series_rot_deg"]), np.asarray(e["series_trans_mm"])
        for i, c in enumerate(e["cameras"]):
            if c == e["ref"]:
                continue
            axes[k, 0].plot(fr, rot[:, i], marker=".", label=c)
            axes[k, 1].plot(fr, tr[:, i], marker=".", label=c)
        for ax in axes[k]:
            for j, pos in enumerate(e.get("gt_moves", [])):
                ax.axvline(fr[pos + 1], color="0.4", ls=":", label="gt camera moves" if j == 0 else None)
        axes[k, 0].set_ylabel("rotation error (deg)")
        axes[k, 1].set_ylabel("translation error (mm)")
        for ax in axes[k]:
            ax.set_title(f"{r['name']}: {label} (vs gt, relative to {e['ref']})", fontsize=9)
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
            ax.ticklabel_format(axis="y", useOffset=False)
            ax.set_ylim(bottom=0)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("frame")
    _save(fig, path)
    return True


def plot_fps(report: dict, path: Path) -> bool:
    rigs = [r for r in report["rigs"] if r.get("sweep") and r["sweep"]["cams"]]
    if not rigs:
        return False
    fig, axes = plt.subplots(1, len(rigs), figsize=(6 * len(rigs), 4), squeeze=False, constrained_layout=True)
    for j, r in enumerate(rigs):
        sw, ax = r["sweep"], axes[0, j]
        for m, rows in sw["methods"].items():
            line = ax.plot(sw["cams"], [np.nan if x["fps_compute"] is None else x["fps_compute"] for x in rows], marker="o", label=f"{m} compute")
            ax.plot(sw["cams"], [np.nan if x["fps_end_to_end"] is None else x["fps_end_to_end"] for x in rows], marker="s", ls="--", color=line[0].get_color(), label=f"{m} end-to-end")
        ax.set_xlabel("cameras")
        ax.set_ylabel("frames per second")
        ax.set_yscale("log")
        ax.set_xticks(sw["cams"])
        ax.set_title(f"{r['name']}: FPS vs cameras ({report['machine']['device']})")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    _save(fig, path)
    return True


def plot_depth_cut(report: dict, path: Path) -> bool:
    """Precision vs recall at 1 cm of each baseline over its depth cuts (labelled), SPARK as a star, iso-F lines."""
    rigs = [r for r in report["rigs"] if r.get("depth_cut_sweep")]
    if not rigs:
        return False
    fig, axes = plt.subplots(1, len(rigs), figsize=(6.5 * len(rigs), 5), squeeze=False, constrained_layout=True)
    for j, r in enumerate(rigs):
        sw, ax = r["depth_cut_sweep"], axes[0, j]
        rr = np.linspace(0.01, 1, 200)
        for f in (0.5, 0.6, 0.7, 0.8, 0.9, 0.95):
            pp = f * rr / (2 * rr - f)
            ok = (pp > 0) & (pp <= 1) & (2 * rr > f)
            ax.plot(rr[ok], pp[ok], color="0.85", lw=0.8, zorder=0)
            if ok.any():
                ax.annotate(f"F={f:g}", (rr[ok][-1], pp[ok][-1]), fontsize=6, color="0.6")
        for fam, d in sw["families"].items():
            xs = [np.nan if x.get("r_1cm") is None else x["r_1cm"] for x in d["rows"]]
            ys = [np.nan if x.get("p_1cm") is None else x["p_1cm"] for x in d["rows"]]
            line = ax.plot(xs, ys, marker="o", label=f"{fam} (cut swept)")
            labels: dict[tuple, list[str]] = {}  # cuts giving the same point (beyond the sensor's range) share a label
            for x, y, row in zip(xs, ys, d["rows"]):
                labels.setdefault((round(x, 2), round(y, 2)), []).append(row["cut_label"])
            for (x, y), names in labels.items():
                ax.annotate(" = ".join(names), (x, y), fontsize=7, color=line[0].get_color(), xytext=(3, 3), textcoords="offset points")
        sp = sw.get("spark")
        if sp and sp.get("r_1cm") is not None and sp.get("p_1cm") is not None:
            ax.plot([sp["r_1cm"]], [sp["p_1cm"]], marker="*", ms=14, color="k", ls="none", label="spark")
        ax.set_xlabel("recall at 1 cm (visible gt surface covered)")
        ax.set_ylabel("precision at 1 cm (output points on the surface)")
        ax.set_title(f"{r['name']}: baselines over their depth cut")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower left")
    _save(fig, path)
    return True


def write_report(report: dict, out: Path) -> dict[str, Path]:
    """Write report.json, the plots and report.md into `out` (each file atomically). Returns the paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    given, report = report, clean_json(report)
    plots = {}
    plot_per_frame(report, out / PLOTS["per_frame"])
    plots["per-frame E_geom and E_temp"] = PLOTS["per_frame"]
    if plot_extrinsics(report, out / PLOTS["extrinsics"]):
        plots["extrinsic error over frames"] = PLOTS["extrinsics"]
    if plot_fps(report, out / PLOTS["fps"]):
        plots["FPS vs cameras"] = PLOTS["fps"]
    if plot_depth_cut(report, out / PLOTS["depth_cut"]):
        plots["precision vs recall over the depth cut"] = PLOTS["depth_cut"]
    report["plots"] = given["plots"] = dict(plots)
    with atomic_file(out / "report.json") as tmp:
        tmp.write_text(json.dumps(report, indent=1))
    with atomic_file(out / "report.md") as tmp:
        tmp.write_text(format_markdown(report, plots))
    return {"json": out / "report.json", "md": out / "report.md", **{k: out / v for k, v in plots.items()}}

"""Reports as text: aligned plain-text or Markdown tables of eval, diff and info."""

from __future__ import annotations

import json
from datetime import datetime, timezone
from pathlib import Path

import numpy as np


def table(headers: list[str], rows: list[list], markdown: bool = False) -> str:
    cells = [[_cell(c) for c in r] for r in rows]
    if markdown:
        lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
        return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in cells])
    widths = [max(len(h), *(len(r[i]) for r in cells)) if cells else len(h) for i, h in enumerate(headers)]
    fmt = lambda r: "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths)))
    return "\n".join([fmt(headers), fmt(["-" * w for w in widths])] + [fmt(r) for r in cells])


def _cell(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3f}"
    return str(v)


def format_report(r: dict, markdown: bool = False) -> str:
    h = (lambda s: f"\n## {s}\n") if markdown else (lambda s: f"\n{s}\n{'=' * len(s)}")
    out = [f"# eval of run {r['run']} on session {r['session']} ({r['frames']} frames)" if markdown
           else f"eval of run {r['run']} on session {r['session']} ({r['frames']} frames)"]
    d = r["detection"]
    out.append(h("Detection (IoU >= 0.5)"))
    if "skipped" in d:
        out.append(f"skipped: {d['skipped']}")
    else:
        if d["class_agnostic"]:
            out.append("class-agnostic detector: per ground-truth class recall; precision and AP over all")
            rows = [[c, v["gt"], v["tp"], v["recall"], v["mean_iou"]] for c, v in d["classes"].items()]
            a = d["all"]
            rows.append(["all", a["gt"], a["tp"], a["recall"], a["mean_iou"]])
            out.append(table(["class", "gt", "TP", "recall", "mean IoU"], rows, markdown))
            out.append(f"\nall: {a['detections']} detections, TP {a['tp']}, FP {a['fp']}, precision "
                       f"{_cell(a['precision'])}, recall {_cell(a['recall'])}, AP@0.5 {_cell(a['ap50'])}")
        else:
            rows = [[c, v["gt"], v["detections"], v["tp"], v["fp"], v["precision"], v["recall"], v["ap50"],
                     v["mean_iou"]] for c, v in d["classes"].items()]
            a = d["all"]
            rows.append(["all", a["gt"], a["detections"], a["tp"], a["fp"], a["precision"], a["recall"],
                         a["ap50"], a["mean_iou"]])
            out.append(table(["class", "gt", "det", "TP", "FP", "precision", "recall", "AP@0.5", "mean IoU"],
                             rows, markdown))
            out.append(f"\nmAP@0.5 {_cell(a.get('map50'))}")
            if "boxes" in d:
                b = d["boxes"]
                out.append(f"boxes whatever their class: {b['detections']} detections, TP {b['tp']}, FP {b['fp']}, "
                           f"AP@0.5 {_cell(b['ap50'])}, mean IoU {_cell(b['mean_iou'])}")
    if "classes" in r:
        out.append(h("Object classes (detections matched at IoU >= 0.5, whatever their class)"))
        out.append(classes_text(r["classes"], markdown))
    if "rooms" in r:
        out.append(h("Per class, as the thesis's tables 4.8-4.16"))
        out.append(thesis_text(r["rooms"], r["session"], markdown))
    m = r["material"]
    out.append(h("Material"))
    if "skipped" in m:
        out.append(f"skipped: {m['skipped']}")
    else:
        out.append(f"per detection {m['detection_accuracy']:.3f} over {m['detections']}; "
                   f"per object {m['object_accuracy']:.3f} over {len(m['objects'])} objects\n")
        rows = [[o["id"], o["class"], o["material"], o["predicted"], o["frames"], o["agreement"], o["correct"]]
                for o in m["objects"]]
        out.append(table(["object", "class", "material", "predicted", "frames", "agreement", "correct"], rows,
                         markdown))
        out.append("")
        out.append(table(["material", "objects", "accuracy"],
                         [[k, v["objects"], v["accuracy"]] for k, v in m["per_class"].items()], markdown))
        out.append("\nconfusion (rows truth, columns predicted):")
        out.append(confusion_text(m["confusion"], markdown))
    for title, section, text in (("Poses", r["poses"], pose_text), ("Map", r["map"], map_text)):
        out.append(h(title))
        out.append(f"skipped: {section['skipped']}" if "skipped" in section else text(section, markdown))
    out.append(h("Timing (ms/frame)"))
    if r["timing"]:
        out.append(table(["stage", "frames", "mean", "p50", "p95"],
                         [[s, v["frames"], v["ms_mean"], v["ms_p50"], v["ms_p95"]] for s, v in r["timing"].items()],
                         markdown))
    else:
        out.append("no timing channels")
    return "\n".join(out) + "\n"


def classes_text(c: dict, markdown: bool) -> str:
    """Top-class accuracy of matched detections, per ground-truth class, and the commonest confusions."""
    if "skipped" in c:
        return f"skipped: {c['skipped']}"
    rows = [[k, v["boxes"], v["right"], v["accuracy"], v["unknown"]] for k, v in c["per_class"].items()]
    rows.append(["all", c["boxes"], round(c["top_class_accuracy"] * c["boxes"]), c["top_class_accuracy"],
                 round(c["unknown_share"] * c["boxes"])])
    text = table(["class", "boxes", "right", "accuracy", "unknown"], rows, markdown)
    if c["confusions"]:
        text += "\n\ncommonest confusions: " + ", ".join(f"{k} {v}" for k, v in c["confusions"].items())
    return text


def thesis_text(t: dict, session: str, markdown: bool) -> str:
    """Table 4.8's columns per class, then the room's line as table 4.17 gives it."""
    if "skipped" in t:
        return f"skipped: {t['skipped']}"
    rows = [[k, v["detections"], v["material"], v["iou"], v["ap50"], v["tp"], v["fp"]] for k, v in t["rows"].items()]
    text = table(["object", "detections", "material prediction", "IoU", "AP@0.5", "TP", "FP"], rows, markdown)
    return text + "\n\n" + table(["session", "IoU", "mAP@0.5"], [[session, t["mean_iou"], t["map50"]]], markdown)


def pose_text(p: dict, markdown: bool) -> str:
    """One line of the pose counts, then ATE and RPE as rows of rmse, mean, median, max."""
    head = ", ".join(f"{k} {_cell(p[k])}" for k in ("topic", "frames", "posed", "posed_fraction", "lost_frames",
                                                   "a_topic", "b_topic", "frames_both", "frames_only_a", "frames_only_b") if k in p)
    rows = []
    for name, unit, d in (("ATE", "m", p.get("ate_m")),
                          ("RPE 1 frame", "m", p.get("rpe_frame", {}).get("trans")),
                          ("RPE 1 frame", "deg", p.get("rpe_frame", {}).get("rot")),
                          ("RPE 1 s", "m", p.get("rpe_1s", {}).get("trans")),
                          ("RPE 1 s", "deg", p.get("rpe_1s", {}).get("rot"))):
        if d:
            rows.append([name, unit, d["rmse"], d["mean"], d["median"], d["max"]])
    text = head + "\n" + table(["error", "unit", "rmse", "mean", "median", "max"], rows, markdown)
    if "max_deviation" in p:
        dev = p["max_deviation"]
        text += f"\nlargest deviation {dev['m']:.3f} m at {dev['s']:.2f} s"
    return text


def metric_rows(d: dict, prefix: str = "") -> list[list]:
    """[dotted name, value] of every scalar in nested dicts (lists are left to their own tables)."""
    rows = []
    for k, v in d.items():
        if isinstance(v, dict):
            rows += metric_rows(v, f"{prefix}{k}.")
        elif not isinstance(v, list):
            rows.append([f"{prefix}{k}", v])
    return rows


def map_text(mp: dict, markdown: bool) -> str:
    text = table(["metric", "value"], metric_rows(mp), markdown)
    objects = mp.get("objects")
    if objects:
        seen = [o for o in objects if o.get("observed", True)]
        keys = [k for k in objects[0] if not isinstance(objects[0][k], (dict, list))]
        text += "\n\n" + table(keys, [[o.get(k) for k in keys] for o in seen], markdown)
        if len(seen) < len(objects):
            text += f"\n({len(objects) - len(seen)} ground-truth objects the map never observed are in the JSON report)"
    return text


def confusion_text(conf: dict, markdown: bool, corner: str = "truth \\ pred") -> str:
    labels, mat = conf["labels"], np.asarray(conf["matrix"])
    used = [i for i in range(len(labels)) if mat[i].sum() or mat[:, i].sum()]
    short = [labels[i][:5] for i in used]
    return table([corner] + short, [[labels[i]] + [int(mat[i, j]) for j in used] for i in used], markdown)


def format_diff(r: dict, markdown: bool = False) -> str:
    h = (lambda s: f"\n## {s}\n") if markdown else (lambda s: f"\n{s}\n{'=' * len(s)}")
    title = f"diff of runs {r['a']} (A) and {r['b']} (B) on session {r['session']}"
    out = [f"# {title}" if markdown else title]
    f = r["flow"]
    out.append(h("Flow"))
    out.append(f"shared stages (same cache key): {', '.join(f['shared']) or 'none'}; "
               f"recomputed: {', '.join(f['recomputed']) or 'none'}")
    if f["only_a"] or f["only_b"]:
        out.append(f"only in A: {', '.join(f['only_a']) or '-'}; only in B: {', '.join(f['only_b']) or '-'}")
    rows = [[f"{s}.{k}", va, vb] for s, d in f["changed"].items() for k, (va, vb) in d.items()]
    out.append(table(["parameter", "A", "B"], rows, markdown) if rows else "no parameter differs")
    for name, text in (("Detections", _section(r["detection"], markdown, ("per_class",))),
                       ("Materials", _section(r["material"], markdown, ("changes", "confusion"))),
                       ("Poses", r["poses"].get("skipped") and f"skipped: {r['poses']['skipped']}"
                        or pose_text(r["poses"], markdown)),
                       ("Map", _section(r["map"], markdown, ("objects",)))):
        out.append(h(name))
        out.append(text)
        if name == "Detections" and "per_class" in r["detection"]:
            out.append("")
            out.append(table(["class", "A", "B"], [[c, v["a"], v["b"]] for c, v in r["detection"]["per_class"].items()],
                             markdown))
        if name == "Materials" and "confusion" in r["material"]:
            out.append("\nA (rows) x B (columns):")
            out.append(confusion_text(r["material"]["confusion"], markdown, "A \\ B"))
        if name == "Map" and isinstance(r["map"].get("objects"), dict):
            o = r["map"]["objects"]
            out.append("\nobjects: " + ", ".join(f"{k} {v}" for k, v in o.items() if not isinstance(v, list)))
            for x in o.get("relabelled_objects", [])[:20]:
                out.append(f"  object A#{x['a_id']} / B#{x['b_id']}: {x['a']} -> {x['b']}")
    out.append(h("Timing (ms/frame)"))
    rows = [[s, v["a_ms"], v["b_ms"], v["ratio"]] for s, v in r["timing"].items()]
    out.append(table(["stage", "A", "B", "B/A"], rows, markdown) if rows else "no timing channels")
    return "\n".join(out) + "\n"


def _section(d: dict, markdown: bool, nested: tuple) -> str:
    if "skipped" in d:
        return f"skipped: {d['skipped']}"
    return table(["metric", "value"], metric_rows({k: v for k, v in d.items() if k not in nested}), markdown)


def _fmt_time(ns: int | None) -> str:
    if ns is None:
        return "-"
    return datetime.fromtimestamp(ns / 1e9, tz=timezone.utc).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3]


def _fmt_bytes(n: int) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return str(n)


def format_summary(s: dict) -> str:
    """`matlens info` of one file: its line, the span, the channel table and the provenance."""
    lines = []
    span = (s["end_ns"] - s["start_ns"]) / 1e9 if s["start_ns"] is not None else 0.0
    state = "complete" if s["complete"] else "INCOMPLETE"
    lines.append(f"{s['path']}  {_fmt_bytes(s['bytes'])}  profile {s['profile'] or '-'}  {state}  "
                 f"{s['messages']} messages  {s.get('chunks', 0)} chunks")
    lines.append(f"  span {span:.3f} s  {_fmt_time(s['start_ns'])} .. {_fmt_time(s['end_ns'])} UTC")
    if s["problem"]:
        lines.append(f"  problem: {s['problem']}")
    if s["channels"]:
        w_topic = max(len(c["topic"]) for c in s["channels"])
        w_type = max(len(c["type"]) for c in s["channels"])
        lines.append(f"  {'topic':<{w_topic}}  {'type':<{w_type}}  {'count':>7}  {'rate Hz':>8}  {'span s':>8}")
        for c in s["channels"]:
            rate = f"{c['rate_hz']:.2f}" if c["rate_hz"] else "-"
            cspan = f"{(c['end_ns'] - c['start_ns']) / 1e9:.3f}" if c["start_ns"] is not None else "-"
            lines.append(f"  {c['topic']:<{w_topic}}  {c['type']:<{w_type}}  {c['count']:>7}  {rate:>8}  {cspan:>8}")
    prov = s["provenance"]
    if prov:
        lines.append(f"  provenance: stage {prov.get('stage', '?')} v{prov.get('stage_version', '?')}, "
                     f"code {prov.get('code_version', '?')}, {prov.get('frames', '?')} frames in "
                     f"{float(prov.get('seconds', 0)):.2f} s")
        if prov.get("params"):
            lines.append(f"    params: {json.dumps(prov['params'], sort_keys=True)}")
        for name, digest in (prov.get("inputs") or {}).items():
            lines.append(f"    input: {name} {digest}")
    return "\n".join(lines)


INVENTORY_COLUMNS = ("id", "class", "material", "confidence", "size_m", "position_m", "first_seen_s", "last_seen_s",
                     "observations")


def inventory_rows(inv: dict) -> list[list]:
    """One row per object; sizes and positions as x x y x z and (x, y, z) in metres."""
    return [[o["id"], o["class"], o["material"], o["confidence"], " x ".join(f"{v:.2f}" for v in o["size_m"]),
             "(" + ", ".join(f"{v:.2f}" for v in o["position_m"]) + ")", o["first_seen_s"], o["last_seen_s"],
             o["observations"]] for o in inv["objects"]]


CSV_COLUMNS = ("id", "class", "material", "confidence", "size_x_m", "size_y_m", "size_z_m", "x_m", "y_m", "z_m",
               "first_seen_s", "last_seen_s", "observations")


def inventory_csv_rows(inv: dict) -> list[list]:
    """The objects with every number in a column of its own, for spreadsheets."""
    return [[o["id"], o["class"], o["material"], "" if o["confidence"] is None else round(o["confidence"], 4),
             *o["size_m"], *o["position_m"], o["first_seen_s"], o["last_seen_s"], o["observations"]]
            for o in inv["objects"]]


def format_inventory(inv: dict, markdown: bool = False, plan: str | None = None) -> str:
    h = (lambda s: f"\n## {s}\n") if markdown else (lambda s: f"\n{s}\n{'=' * len(s)}")
    title = f"inventory of run {inv['run']} on session {inv['session']}: {len(inv['objects'])} objects"
    out = [f"# {title}" if markdown else title]
    out.append(h(f"Objects (map frame {inv['frame_id'] or '-'}; seconds from the first frame)"))
    out.append(table(list(INVENTORY_COLUMNS), inventory_rows(inv), markdown) if inv["objects"] else "no objects")
    materials = list(inv["materials"])
    out.append(h("Counts per class and material"))
    out.append(table(["class"] + materials + ["total"],
                     [[c] + [row.get(m, 0) for m in materials] + [sum(row.values())] for c, row in
                      sorted(inv["counts"].items())] + [["total"] + [inv["materials"][m] for m in materials]
                                                        + [len(inv["objects"])]], markdown))
    if inv["unsure"]:
        out.append(f"\n{inv['unsure']} objects are `other`: no material was sure enough.")
    if inv.get("unknown_class"):
        out.append(f"\n{inv['unknown_class']} objects are `unknown`: no object class was sure enough.")
    if plan:
        out.append(f"\n![top-down plan]({plan})" if markdown else f"\nplan: {plan}")
    return "\n".join(out) + "\n"


def format_batch(r: dict) -> str:
    """The end table of `matlens batch`: one row per (session, flow) pair."""
    rows = []
    for p in r["pairs"]:
        ran = [k for k, v in p["stages"].items() if v == "run"]
        reused = [k for k, v in p["stages"].items() if v == "reused"]
        rows.append([Path(p["session"]).name, p["run"] or p["flow"], ", ".join(ran) or "-", ", ".join(reused) or "-",
                     f"{p['seconds']:.1f}", p["status"]])
    out = [table(["session", "flow", "stages run", "reused", "seconds", "status"], rows)]
    for p in r["pairs"]:
        if p["error"]:
            out.append(f"{Path(p['session']).name} x {p['flow']}: {p['error']}")
    out.append(f"{r['ok']} of {len(r['pairs'])} pairs finished in {r['seconds']:.1f} s on {r['where']}"
               + (f"; {r['failed']} failed" if r["failed"] else ""))
    return "\n".join(out) + "\n"


def format_diff_batch(r: dict) -> str:
    """`matlens diff-batch`: per-session diffs of two runs, then their mean and worst."""
    metrics = list(r["summary"])
    rows = [[Path(s["session"]).name] + [s[m] for m in metrics] for s in r["sessions"]]
    rows.append(["mean"] + [r["summary"][m]["mean"] for m in metrics])
    rows.append(["worst"] + [r["summary"][m]["worst"] for m in metrics])
    out = [f"diff of runs {r['a']} (A) and {r['b']} (B) over {len(r['sessions'])} sessions",
           table(["session"] + metrics, rows)]
    for m in metrics:
        w = r["summary"][m]
        if w["worst_session"]:
            out.append(f"worst {m}: {Path(w['worst_session']).name}")
    for s in r["sessions"]:
        if s["error"]:
            out.append(f"{Path(s['session']).name}: {s['error']}")
    return "\n".join(out) + "\n"

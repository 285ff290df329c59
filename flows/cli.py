"""`matlens`: one command with subcommands. Bad input is one sentence and exit status 2."""

from __future__ import annotations

import argparse
import errno
import json
import math
import os
import sys
from pathlib import Path

from matlens.schemas.errors import MatlensError
from matlens.flows.progress import reporting, to_stderr
from matlens.flows.log.rosbag import as_mcap, is_ros_log
from matlens.flows.log.session import SESSION_FILE, Session


def _log_paths(arg: str) -> list[Path]:
    """A LOG argument: an .mcap file, a session folder (with all its runs) or a run folder; a ROS 1
    bag or a rosbag2 folder or .db3 is read as a temporary MCAP (flows/log/rosbag.py)."""
    p = Path(arg)
    if is_ros_log(p) and not (p / SESSION_FILE).is_file():
        return [as_mcap(p)]
    if p.is_dir():
        if (p / SESSION_FILE).is_file():
            s = Session(p)
            return s.log() + [f for run in s.runs() for f in s.sidecars(run)]
        files = sorted(p.glob("*.mcap"))
        if not files:
            raise MatlensError(f"{p} holds no {SESSION_FILE} and no .mcap files; give a session, a run folder or an .mcap file.")
        return files
    return [p]


def _emit_json(data, where: str) -> None:
    """`--json` (or `--json -`): JSON on standard output."""
    json.dump(data, sys.stdout, indent=2, default=str)
    print()


def _size(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.is_dir() else p.stat().st_size


def cmd_info(args) -> int:
    from matlens.flows.log.summary import summarize
    from matlens.flows.report.tables import format_summary

    summaries = []
    for arg in args.logs:
        for p in _log_paths(arg):
            s = summarize(p)
            if is_ros_log(Path(arg)) and not (Path(arg) / SESSION_FILE).is_file():  # name the bag, not the copy
                s.update(path=str(arg), bytes=_size(Path(arg)), chunks=0,
                         profile="ros1 bag" if Path(arg).suffix == ".bag" else "rosbag2")
            summaries.append(s)
    if args.json:
        _emit_json(summaries, args.json)
    if args.json != "-":
        for s in summaries:
            print(format_summary(s))
    return 0


def cmd_repair(args) -> int:
    from matlens.flows.log.repair import repair

    result = repair(args.src, args.output, force=args.force)
    tail = f" (input: {result['stop']})" if result["stop"] else ""
    print(f"wrote {args.output}: {result['messages']} messages from {result['chunks']} complete chunks{tail}")
    for what in result["dropped"]:
        print(f"  dropped: {what}")
    return 0


def cmd_bundle(args) -> int:
    from matlens.flows.log.repair import bundle, bundle_rosbag2

    if (args.output is None) == (args.rosbag2 is None):
        raise MatlensError("bundle writes one output: give -o F.mcap or --rosbag2 DIR.")
    session = Session.open(args.session)
    if args.rosbag2 is not None:
        n = bundle_rosbag2(session.log(args.run), Path(args.rosbag2), force=args.force)
    else:
        n = bundle(session.log(args.run), Path(args.output), force=args.force)
    print(f"wrote {args.output or args.rosbag2}: {n} messages from {session.name} and run {args.run}")
    return 0


def cmd_simulate(args) -> int:
    from matlens.flows.sim.simulate import simulate

    path = simulate(Path(args.out), args.room, args.frames, args.seed, args.width, args.height, args.fps,
                    args.voxel_size, motion=args.motion, transport=args.transport, jpeg_quality=args.jpeg_quality)
    print(f"wrote {path}")
    return 0


def cmd_run(args) -> int:
    from matlens.flows.pipeline.flowdef import load_flow
    from matlens.flows.pipeline.runner import run_flow

    session = Session.open(args.session)
    flow = load_flow(args.flow, args.set)
    report = run_flow(session, flow, args.run or flow.name, force=args.force, workers=args.workers,
                      one_pass=not args.stage_by_stage)
    for name, st in report["stages"].items():
        extra = f"{st['frames']} frames in {st['seconds']:.1f} s" if st["status"] == "run" else f"from {st['from']}"
        print(f"  {name:<12} {st['status']:<7} {extra}" + (f"  warnings: {'; '.join(st['warnings'])}" if st["warnings"] else ""))
    print(f"run {report['run']} of {session.name}: {report['seconds']:.1f} s, sidecars in {session.run_dir(report['run'])}")
    return 0


def _json_out(report: dict, target: str | None, text: str) -> None:
    """The table on stdout and the JSON in a file; with `--json -` the JSON alone on stdout (as eval and diff)."""
    from matlens.flows.report.files import write_reports

    if target != "-":
        print(text, end="")
    write_reports(report, None, target, None)


def cmd_batch(args) -> int:
    from matlens.flows.pipeline.batch import run_batch
    from matlens.flows.report.tables import format_batch

    if args.workers is not None and not 1 <= args.workers <= 1024:
        raise MatlensError(f"--workers must be within [1, 1024], not {args.workers}.")
    if args.workers is not None and args.ray != "local":
        raise MatlensError("--workers sets the CPUs of a Ray started here; use it with `--ray local` "
                           "(a cluster has the CPUs its nodes have).")
    if args.range_frames is not None and args.range_frames < 1:
        raise MatlensError(f"--range-frames must be at least 1, not {args.range_frames}.")
    report = run_batch(args.sessions, args.flow, args.set, args.ray, args.workers, args.force, args.range_frames)
    _json_out(report, args.json, format_batch(report))
    return 2 if report["failed"] else 0


def cmd_diff_batch(args) -> int:
    from matlens.flows.analysis.diff import diff_batch
    from matlens.flows.report.tables import format_diff_batch

    if len(args.items) < 3:
        raise MatlensError("diff-batch needs at least one session and two run names: SESSION... RUN_A RUN_B.")
    from matlens.flows.pipeline.batch import expand_sessions

    sessions = expand_sessions(args.items[:-2])
    report = diff_batch(sessions, args.items[-2], args.items[-1])
    _json_out(report, args.json, format_diff_batch(report))
    return 0


def cmd_runs(args) -> int:
    from matlens.flows.pipeline.runner import list_runs

    session = Session.open(args.session)
    rows = list_runs(session)
    if args.json:
        _emit_json(rows, args.json)
        return 0
    if not rows:
        print(f"{session.name} has no runs yet (start one with `matlens run {args.session}`)")
    for r in rows:
        stages = ", ".join(f"{k} ({v})" for k, v in r["stages"].items()) or "-"
        secs = f"{r['seconds']:.1f} s" if r["seconds"] is not None else r["state"]
        print(f"{r['run']:<16} {r['finished'] or '-':<26} flow {r['flow']:<12} {secs:>9}  {stages}")
    return 0


def _latest_run(session: Session) -> list[str]:
    """The most recently finished complete run, as a --run list (empty: the session has none)."""
    from matlens.flows.pipeline.runner import list_runs

    done = [r for r in list_runs(session) if r["state"] == "complete"]
    return [max(done, key=lambda r: (r["finished"], r["run"]))["run"]] if done else []


def cmd_view(args) -> int:
    from matlens.flows.report.view import open_hint, view

    for name in ("start", "end"):
        value = getattr(args, name)
        if value is not None and not (math.isfinite(value) and 0 <= value <= 1e7):
            raise MatlensError(f"--{name} must be within [0, 10000000] seconds from the start of the log, not {value!r}.")
    if args.start is not None and args.end is not None and args.end <= args.start:
        raise MatlensError(f"--end ({args.end}) must come after --start ({args.start}).")
    if args.topics is not None:
        import re

        try:
            re.compile(args.topics)
        except re.error as exc:
            raise MatlensError(f"--topics {args.topics!r} is not a regular expression ({exc}).") from None
    if not 1 <= args.port <= 65535:
        raise MatlensError(f"--port must be within [1, 65535], not {args.port}.")
    target = Path(args.target)
    out = Path(args.output) if args.output else None
    shown = target
    if is_ros_log(target) and not (target / SESSION_FILE).is_file():
        if args.run:
            raise MatlensError("--run applies to a session folder, not to a ROS bag.")
        shown = as_mcap(target)  # read through rosbags, shown like any MCAP
        if out is None and not (args.spawn or args.web):
            out = target.parent / (target.stem + ".rrd")
    elif not target.is_file():
        if args.run and args.no_runs:
            raise MatlensError("give --run or --no-runs, not both.")
        if not args.run and not args.no_runs:
            args.run = _latest_run(Session.open(target))
    if out is None and not (args.spawn or args.web):
        if target.is_file():
            out = target.with_suffix(".rrd")
        else:
            base = Session.open(target)
            out = (base.run_dir(args.run[-1]) if args.run else base.root) / ("-".join(args.run or ["session"]) + ".rrd")
    result = view(str(shown), args.run, out, args.spawn, args.web, args.port, args.topics, args.start, args.end)
    if args.run:
        print(f"showing run {' and '.join(args.run)} of {target} (--run picks another, --no-runs the raw session)")
    for topic, why in sorted(result["skipped"].items()):
        print(f"  not shown: {topic} ({why})")
    if out is not None and not (args.spawn or args.web):
        print(f"wrote {out}; {open_hint(out)}")
    elif args.web:
        import time

        try:
            while True:
                time.sleep(1)
        except KeyboardInterrupt:
            pass
    return 0


def cmd_report(args) -> int:
    import csv
    import io

    from matlens.flows.analysis.inventory import inventory, load, plan_points
    from matlens.flows.log.session import check_output, write_atomic
    from matlens.flows.report.files import write_reports
    from matlens.flows.report.plots import plan_png
    from matlens.flows.report.tables import CSV_COLUMNS, format_inventory, inventory_csv_rows

    for target in (args.csv, args.plan):
        if target:
            check_output(target)
    name, log = load(args.session, args.run)
    inv = inventory(name, args.run, log)
    plan = args.plan or (str(Path(args.markdown).with_suffix("")) + "-plan.png" if args.markdown else None)
    if plan:
        plan_png(plan_points(log), inv["objects"], Path(plan), f"{name} / {args.run}")
    _print_unless_json(format_inventory(inv, plan=plan), args)
    rel = Path(plan).name if plan and args.markdown and Path(plan).parent == Path(args.markdown).parent else plan
    write_reports(inv, lambda r, markdown: format_inventory(r, markdown, rel), args.json, args.markdown)
    if args.csv:
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(CSV_COLUMNS)
        w.writerows(inventory_csv_rows(inv))
        write_atomic(Path(args.csv), buf.getvalue())
    return 0


def cmd_import(args) -> int:
    from matlens.flows.sources.ingest import import_source
    from matlens.schemas.topics import TF_STATIC

    result = import_source(Path(args.src), Path(args.out), args.intrinsics, colour_topic=args.color_topic,
                           depth_topic=args.depth_topic, info_topic=args.info_topic, transport=args.transport,
                           jpeg_quality=args.jpeg_quality)
    extra = f", {result['frames_without_pose']} without ground-truth pose" if result["frames_without_pose"] else ""
    print(f"wrote {result['path']}: {result['frames']} frame pairs{extra}")
    if result.get("camera"):
        print(f"  camera topics normalised: {', '.join(result['camera'])}")
    for topic, c in sorted(result.get("copied", {}).items()):
        note = " (merged into one latched message)" if topic == TF_STATIC else ""
        print(f"  copied {topic} [{c['type']}]: {c['messages']} messages{note}")
    for topic in result.get("replaced", []):
        print(f"  replaced {topic} by the normalised camera topic of that name")
    return 0


def cmd_record(args) -> int:
    from matlens.flows.sources.record import record

    r = record(Path(args.out), args.serial, args.duration, args.width, args.height, args.fps,
               Path(args.from_file) if args.from_file else None, args.real_time,
               replay=Path(args.replay) if args.replay else None, view=args.view, flow=args.flow,
               repeat=args.repeat, transport=args.transport, jpeg_quality=args.jpeg_quality)
    print(f"wrote {r['path']}: {r['frames']} frames over {r['seconds']:.1f} s, {r['bytes'] / 1e6:.1f} MB, "
          f"dropped {r['dropped_queue']} (writer behind) + {r['dropped_camera']} (camera)")
    if "view" in r:
        v = r["view"]
        print(f"live view: {v['shown']} frames shown, {v['skipped']} skipped (the viewer was busy)"
              + (f", wrote {v['path']}" if v.get("path") else ""))
    return 0


def _transport_args(p, default: str) -> None:
    from matlens.stages.images import JPEG_QUALITY

    p.add_argument("--transport", default=default, metavar="raw|compressed",
                   help="image transport of colour and depth: raw Image, or JPEG colour on .../compressed and "
                        f"lossless compressedDepth (default {default})")
    p.add_argument("--jpeg-quality", type=int, default=JPEG_QUALITY,
                   help=f"JPEG quality of compressed colour, 1 to 100 (default {JPEG_QUALITY})")


def cmd_import_trajectory(args) -> int:
    from matlens.flows.sources.ingest import import_trajectory

    r = import_trajectory(Session.open(args.session), args.run, Path(args.file), args.format, args.max_gap)
    print(f"wrote {r['path']}: {r['poses']} poses on {r['topic']} ({r['unmatched']} session frames without a pose)")
    return 0


def _print_unless_json(text: str, args) -> None:
    """The table on standard output, unless `--json -` puts the JSON there."""
    if getattr(args, "json", None) != "-":
        print(text, end="")


def cmd_eval(args) -> int:
    if args.target == "detect":  # `matlens eval detect DIR`: the flow's detector on hand-labelled real frames
        from matlens.flows.report.files import write_reports
        from matlens.flows.analysis.realset import eval_detect, format_detect

        if len(args.rest) != 1:
            raise MatlensError("give one folder holding a labels.json: matlens eval detect DIR [--flow F].")
        report = eval_detect(args.rest[0], args.flow, args.set)
        _print_unless_json(format_detect(report), args)
        write_reports(report, format_detect, args.json, args.markdown)
        return 0
    if args.target == "material":  # `matlens eval material DATA`: cross-validation of the networks
        from matlens.flows.train.material import eval_material_main

        if len(args.rest) != 1:
            raise MatlensError("give one data folder: matlens eval material DATA [--folds N].")
        args.data = args.rest[0]
        return eval_material_main(args)
    from matlens.flows.analysis.eval import evaluate
    from matlens.flows.report.files import write_reports
    from matlens.flows.report.plots import eval_plots
    from matlens.flows.report.tables import format_report

    if len(args.rest) != 1:
        raise MatlensError("give a session and one run: matlens eval SESSION RUN (or matlens eval material DATA).")
    plots: dict = {}
    report = evaluate(args.target, args.rest[0], plots)
    _print_unless_json(format_report(report), args)
    write_reports(report, format_report, args.json, args.markdown, lambda r, md: eval_plots(r, md, plots))
    return 0


def cmd_diff(args) -> int:
    from matlens.flows.analysis.diff import diff_runs, failing
    from matlens.flows.report.files import write_reports
    from matlens.flows.report.plots import diff_plots
    from matlens.flows.report.tables import format_diff
    from matlens.flows.report.view import diff_rrd

    plots: dict = {}
    report, series = diff_runs(args.session, args.run_a, args.run_b, plots)
    held = failing(report, args.fail_on) if args.fail_on else []
    _print_unless_json(format_diff(report), args)
    write_reports(report, format_diff, args.json, args.markdown, lambda r, md: diff_plots(r, md, series, plots))
    if args.rrd:
        diff_rrd(args.session, args.run_a, args.run_b, Path(args.rrd), series)
        print(f"wrote {args.rrd}")
    if held:
        print(f"matlens diff: failing: {'; '.join(held)}", file=sys.stderr)
        return 1
    return 0


def cmd_train(args) -> int:
    if args.what == "classes":
        from matlens.flows.train.classes import train_classes_main

        return train_classes_main(args)
    from matlens.flows.train.material import train_material_main

    return train_material_main(args)


def cmd_dataset(args) -> int:
    from matlens.flows.train.material import dataset_crops_main

    return dataset_crops_main(args)


def cmd_export_map(args) -> int:
    from matlens.flows.report.exportmap import export_map

    n = export_map(args.session, args.run, args.output)
    print(f"wrote {args.output}: {n} voxels")
    return 0


def cmd_demo(args) -> int:
    from matlens.flows.demo import demo

    return demo(Path(args.out))


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, not {value}")
    return value


def _json_dash(argv: list[str]) -> list[str]:
    """`info`/`runs` take `--json -` like eval and diff do: the `-` (standard output) is their only
    target, so it is dropped before parsing, and `--json` cannot swallow a LOG argument."""
    command = next((a for a in argv if not a.startswith("-")), None)
    if command in ("info", "runs"):
        for i in range(len(argv) - 1, 0, -1):
            if argv[i] == "-" and argv[i - 1] == "--json":
                del argv[i]
    return argv


class _Version(argparse.Action):
    """`matlens --version`: the package version and, in a checkout, its commit (looked up only when asked)."""

    def __call__(self, parser, namespace, values, option_string=None):
        from matlens.flows.log.session import code_version

        print(f"matlens {code_version()}")
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="matlens", description="RGB-D material mapping as an MCAP dataflow.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    parser.add_argument("--version", action=_Version, nargs=0, help="print the version and exit")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("simulate", help="a synthetic D435 session of a room, with ground truth")
    p.add_argument("out", help="session folder to create")
    p.add_argument("--room", default="conference", help="conference, kitchen, office, experiments, swarm or random")
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--voxel-size", type=float, default=0.05, help="ground-truth voxel size, metres")
    p.add_argument("--motion", default="rover",
                   help="rover (driven, camera on its mount) or handheld (carried, 6-DoF, motion blur)")
    _transport_args(p, "raw")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("import", help="a TUM RGB-D folder or a ROS 1/2 bag or MCAP recording as a session")
    p.add_argument("src")
    p.add_argument("out", help="session folder to create")
    p.add_argument("--intrinsics", help="fx,fy,cx,cy when the folder name does not tell the TUM camera")
    p.add_argument("--color-topic", help="colour image topic of a bag (found automatically for realsense-ros)")
    p.add_argument("--depth-topic", help="depth aligned to colour")
    p.add_argument("--info-topic", help="colour camera info")
    _transport_args(p, "raw")
    p.set_defaults(func=cmd_import)

    p = sub.add_parser("record", help="a RealSense D435 (or a RealSense .bag/.db3 played as one) as a session")
    p.add_argument("out", help="session folder to create")
    p.add_argument("--serial", help="the camera's serial number (default: the only one connected)")
    p.add_argument("--duration", type=float, help="seconds to record (default: until Ctrl-C)")
    p.add_argument("--width", type=int, help="colour and depth width (default 640; with --replay the session's)")
    p.add_argument("--height", type=int, help="default 480 (with --replay the session's)")
    p.add_argument("--fps", type=int, help="default 30 (with --replay the session's)")
    p.add_argument("--from-file", help="play a RealSense recording through the same pipeline instead of a camera")
    p.add_argument("--replay", metavar="SESSION",
                   help="play a session through a software D435 (unaligned depth) on the live camera path")
    p.add_argument("--repeat", type=int, default=1, help="with --replay: play the session N times end to end")
    p.add_argument("--real-time", action="store_true",
                   help="play --from-file or --replay at its recorded pace, like a camera (it may then drop frames)")
    p.add_argument("--view", metavar="spawn|web|FILE.rrd",
                   help="stream colour, depth and the camera to Rerun while recording (preview frames may be skipped)")
    p.add_argument("--flow", help="with --view: run this flow's stateless stages (detect, material) on the newest frame")
    from matlens.flows.sources import RECORD_TRANSPORT

    _transport_args(p, RECORD_TRANSPORT)
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("import-trajectory", help="an external SLAM trajectory (TUM or KITTI file) as a pose sidecar of a run")
    p.add_argument("session")
    p.add_argument("run")
    p.add_argument("file")
    p.add_argument("--format", choices=["tum", "kitti"], required=True)
    p.add_argument("--max-gap", type=float, default=0.02, help="TUM: seconds between a pose and its frame, at most")
    p.set_defaults(func=cmd_import_trajectory)

    p = sub.add_parser("run", help="execute a flow over a session, writing one sidecar per stage")
    p.add_argument("session")
    p.add_argument("--flow", default="default", help="a flow name (flows/*.toml) or a .toml file")
    p.add_argument("--run", help="run name (default: the flow's name)")
    p.add_argument("--set", action="append", default=[], metavar="STAGE.PARAM=VALUE", help="override a parameter")
    p.add_argument("--force", action="store_true", help="rerun every stage, reusing nothing")
    p.add_argument("--workers", type=int, default=1, help="worker processes for stateless stages (1 to 64)")
    p.add_argument("--stage-by-stage", action="store_true",
                   help="each stage reads the log itself, one after another (default: stages that can, in one pass)")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("batch", help="many sessions x flows, each pair what `matlens run` does; locally or on Ray")
    p.add_argument("sessions", nargs="+", metavar="SESSION", help="session folders or globs ('recordings/*')")
    p.add_argument("--flow", action="append", default=[], help="a flow name or .toml file; repeat for several (default: default)")
    p.add_argument("--set", action="append", default=[], metavar="STAGE.PARAM=VALUE", help="override a parameter of every flow")
    p.add_argument("--ray", metavar="ADDRESS", help="run on Ray: `local` starts one here, else a cluster address")
    p.add_argument("--workers", type=int, help="with --ray local: the CPUs of that Ray (default: all cores)")
    p.add_argument("--force", action="store_true", help="rerun every stage, reusing nothing")
    p.add_argument("--range-frames", type=int,
                   help="on Ray: a stateless stage of a longer session runs as tasks of this many frames (default 64)")
    p.add_argument("--json", metavar="F", help="also write the table as JSON (`-`: JSON on stdout, table on stderr)")
    p.set_defaults(func=cmd_batch)

    p = sub.add_parser("diff-batch", help="one table of the per-session diffs of two runs, with mean and worst")
    p.add_argument("items", nargs="+", metavar="SESSION... RUN_A RUN_B")
    p.add_argument("--json", metavar="F", help="also write it as JSON (`-`: JSON on stdout, table on stderr)")
    p.set_defaults(func=cmd_diff_batch)

    p = sub.add_parser("runs", help="list the runs of a session")
    p.add_argument("session")
    p.add_argument("--json", action="store_const", const="-", help="JSON on standard output instead of the table "
                   "(`--json -` says the same)")
    p.set_defaults(func=cmd_runs)

    p = sub.add_parser("view", help="a session, its runs or any .mcap as a Rerun recording")
    p.add_argument("target", help="a session folder, an .mcap file, a ROS 1 .bag or a rosbag2 folder or .db3")
    p.add_argument("--run", action="append", default=[], help="a run to show (twice: side by side; default: the "
                   "latest finished run)")
    p.add_argument("--no-runs", action="store_true", help="the raw session alone, without any run")
    p.add_argument("-o", "--output", help="the .rrd to write (default: next to the run or session)")
    p.add_argument("--spawn", action="store_true", help="open a Rerun viewer instead of writing a file")
    p.add_argument("--web", action="store_true", help="serve the web viewer")
    p.add_argument("--port", type=int, default=9090)
    p.add_argument("--topics", help="only topics matching this regular expression")
    p.add_argument("--start", type=float, help="seconds from the start of the log")
    p.add_argument("--end", type=float, help="seconds from the start of the log")
    p.set_defaults(func=cmd_view)

    p = sub.add_parser("info", help="channels, types, counts, rates, span and provenance of logs")
    p.add_argument("logs", nargs="+", metavar="LOG", help="an .mcap file, a session folder or a run folder")
    p.add_argument("--json", action="store_const", const="-", help="JSON on standard output instead of the tables "
                   "(`--json -` says the same)")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("export-map", help="the final labelled map of a run as a PLY point cloud")
    p.add_argument("session")
    p.add_argument("run")
    p.add_argument("-o", "--output", required=True, help="the .ply file to write")
    p.set_defaults(func=cmd_export_map)

    p = sub.add_parser("repair", help="recover every complete chunk of a cut MCAP file into a valid one")
    p.add_argument("src")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--force", action="store_true", help="replace an existing output file (never a recording)")
    p.set_defaults(func=cmd_repair)

    p = sub.add_parser("bundle", help="merge a session and a run into one self-contained MCAP")
    p.add_argument("session")
    p.add_argument("run")
    p.add_argument("-o", "--output", help="the MCAP file to write")
    p.add_argument("--rosbag2", metavar="DIR", help="write a rosbag2 folder instead (metadata.yaml + the MCAP), "
                   "for ros2 bag info/play")
    p.add_argument("--force", action="store_true", help="replace an existing output file (never a recording)")
    p.set_defaults(func=cmd_bundle)

    p = sub.add_parser("eval", help="a run against the session's ground truth (or: eval material DATA)")
    p.add_argument("target", metavar="SESSION", help="a session folder, or the word `material` or `detect`")
    p.add_argument("rest", nargs="*", metavar="RUN",
                   help="the run (after `material`: the crops folder; after `detect`: a folder with a labels.json)")
    p.add_argument("--json", metavar="F", help="also write the report as JSON (-: to standard output, instead of "
                   "the table)")
    p.add_argument("--markdown", metavar="F", help="also write the report as Markdown with PNG plots")
    p.add_argument("--folds", type=int, default=5, help="eval material: cross-validation folds")
    p.add_argument("--arch", action="append", help="eval material: architectures to compare (default all)")
    p.add_argument("--epochs", type=int, help="eval material: training epochs per fold")
    p.add_argument("--test", nargs="+", metavar="DATA", help="eval material: train once on DATA, score on these folders")
    p.add_argument("--model", help="eval material: score this model file on DATA (per crop and per object, or per box "
                   "of DATA/labels.json; default models/material.npz there)")
    p.add_argument("--flow", default="default", help="eval detect: the flow whose detect stage runs")
    p.add_argument("--set", action="append", default=[], metavar="STAGE.PARAM=VALUE",
                   help="eval detect: override a parameter of the flow")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("report", help="the room inventory of a run: objects, materials, sizes, a top-down plan")
    p.add_argument("session")
    p.add_argument("run")
    p.add_argument("--json", metavar="F", help="also write it as JSON (- for standard output instead of the table)")
    p.add_argument("--markdown", metavar="F", help="also write it as Markdown, with the plan beside it")
    p.add_argument("--csv", metavar="F", help="also write the objects as CSV")
    p.add_argument("--plan", metavar="F.png", help="the top-down plan of the map, coloured by material")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("diff", help="what changed between two runs over the same session")
    p.add_argument("session")
    p.add_argument("run_a")
    p.add_argument("run_b")
    p.add_argument("--json", metavar="F", help="also write the report as JSON (-: to standard output, instead of "
                   "the table)")
    p.add_argument("--markdown", metavar="F", help="Markdown with PNG plots")
    p.add_argument("--rrd", metavar="F", help="both runs side by side with the disagreement on the timeline")
    p.add_argument("--fail-on", metavar="EXPR", help="exit 1 when e.g. 'material.agreement < 0.95' holds (or is not measured)")
    p.set_defaults(func=cmd_diff)

    p = sub.add_parser("train", help="train a network: train material DATA... --out MODEL, train classes DATA... --model M --out MODEL")
    what = p.add_subparsers(dest="what", required=True, metavar="WHAT")
    p = what.add_parser("material", help="a material classifier from crop folders or Washington RGB-D Object data")
    p.add_argument("data", nargs="+", help="crop folders (`matlens dataset crops`) or Washington RGB-D Object folders")
    p.add_argument("--out", required=True, help="model file to write (.npz)")
    p.add_argument("--arch", default="ca", choices=("rgb", "depth", "late", "ca"))
    p.add_argument("--backbone", default="resnet18", choices=("resnet18", "resnet34", "resnet50", "efficientnet-lite0"),
                   help="efficientnet-lite0: the RGB stream is the ImageNet classifier (weights from its PyPI wheel), "
                        "its object probabilities mapped to materials a prior")
    p.add_argument("--width", type=float, default=0.25, help="channel width multiplier (1 = torchvision's)")
    p.add_argument("--epochs", type=int, default=8)
    p.add_argument("--size", type=int, default=64, help="crop side in pixels")
    p.add_argument("--margin", type=float, default=0.15, help="context around the box, fraction of its size")
    p.add_argument("--batch", type=_positive_int, default=64)
    p.add_argument("--lr", type=float, help="peak learning rate (default 3e-3, or 3e-4 with --init)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch threads (1: deterministic and polite)")
    p.add_argument("--val-fraction", type=float, default=0.2, help="share of object instances held out for validation")
    p.add_argument("--imagenet", help="a torchvision ImageNet ResNet state dict (.pth) to start from (width 1)")
    p.add_argument("--init", metavar="MODEL", help="fine-tune this model file (its arch, backbone, width, crop size "
                   "and margin are used)")
    p.add_argument("--materials-map", help="category -> material TOML for Washington data")
    p.add_argument("--jitter", type=int, default=0, help="extra copies of each crop with its box moved by up to 10 %%")
    p.add_argument("--context", type=float, default=0.0, help="jittered copies draw their margin from margin +- this")
    p.add_argument("--crop", choices=("box", "square"), help="crop shape (default: square for EfficientNet, else box)")
    p.add_argument("--val", nargs="+", metavar="DATA", help="held-out crop folders (other rooms) for early stopping "
                   "and the temperature, instead of --val-fraction")
    p.add_argument("--classifier-lr", type=float, default=0.1,
                   help="EfficientNet: the ImageNet classifier layer's learning rate, times --lr (0 freezes it)")
    p.add_argument("--other-weight", type=float, default=0.0, help="a frozen head: also learn to be unsure on crops "
                   "whose truth is `other` (outlier exposure), with this weight (0: skip them)")
    p.add_argument("--class-head", metavar="MODEL", help="a frozen model of the same backbone whose class head the "
                   "new model carries (it reads only the frozen stream)")
    p.set_defaults(func=cmd_train)
    p = what.add_parser("classes", help="an object-class head on a material model's frozen backbone")
    p.add_argument("data", nargs="*", help="crop folders from `matlens dataset crops` (sessions with ground truth)")
    p.add_argument("--model", required=True, help="the material model whose backbone the head reads (.npz)")
    p.add_argument("--detections", nargs="+", metavar="SESSION", help="simulated sessions whose run --run has "
                   "detections: each matched to a ground-truth box takes its class, one matching none is background")
    p.add_argument("--val-detections", nargs="+", metavar="SESSION", help="held-out sessions, the same way, for "
                   "early stopping and the temperature")
    p.add_argument("--run", default="default", help="the run holding the detections (default: default)")
    p.add_argument("--out", required=True, help="model file to write: the material model plus the class head")
    p.add_argument("--val", nargs="+", metavar="DATA", help="held-out crop folders (other seeds) for early stopping "
                   "and the temperature")
    p.add_argument("--epochs", type=int, default=60)
    p.add_argument("--hidden", type=_positive_int, default=128, help="units of the head's hidden layer")
    p.add_argument("--members", type=_positive_int, default=5, help="heads trained from successive seeds and "
                   "merged into one that gives their mean logits")
    p.add_argument("--jitter", type=int, default=1, help="extra copies of each crop with its box moved by up to 10 %%")
    p.add_argument("--threshold", type=float, default=0.5, help="below this top class probability the class is unknown")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("dataset", help="export training data: dataset crops SESSION... OUT")
    what = p.add_subparsers(dest="what", required=True, metavar="WHAT")
    p = what.add_parser("crops", help="colour + depth crops of every ground-truth box (or a run's detections), with a manifest")
    p.add_argument("sessions", nargs="+", metavar="SESSION", help="sessions with ground truth, then the output folder")
    p.add_argument("--run", help="crop this run's detections instead, into OUT/unsorted/ to be sorted by hand")
    p.add_argument("--every", type=int, default=3, help="crop every n-th frame")
    p.add_argument("--margin", type=float, default=0.25, help="context kept around each box, fraction of its size")
    p.set_defaults(func=cmd_dataset)

    p = sub.add_parser("demo", help="the main job end to end on a synthetic session")
    p.add_argument("out", nargs="?", default="recordings/demo")
    p.set_defaults(func=cmd_demo)
    return parser


WRITE_ERRORS = {errno.ENOSPC: "the device is full", errno.EFBIG: "the file is too large for its file system",
                errno.EROFS: "the file system is read-only", errno.EACCES: "permission denied",
                errno.EPERM: "permission denied", errno.EDQUOT: "the disk quota is used up",
                errno.EIO: "an input/output error"}


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = _json_dash(list(sys.argv[1:] if argv is None else argv))
    args, extra = parser.parse_known_args(argv)
    if extra:  # `dataset crops SESSION --run RUN OUT`: argparse stops a list of positionals at an option
        if getattr(args, "sessions", None) is None or any(e.startswith("-") for e in extra):
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
        args.sessions += extra
    try:
        with reporting(to_stderr):
            status = args.func(args) or 0
        sys.stdout.flush()  # a full device or closed pipe on stdout is reported here, not at exit
        return status
    except MatlensError as exc:
        if args.debug:
            raise
        print(f"matlens: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # `matlens info ... | head`: the reader has what it wants; stop quietly, without a traceback
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except OSError as exc:
        if args.debug or exc.errno not in WRITE_ERRORS:
            raise
        _quiet_stdout()
        where = f" {exc.filename}" if exc.filename else ""
        print(f"matlens: error: cannot write{where}: {WRITE_ERRORS[exc.errno]}; nothing already recorded "
              "was changed (free space or choose another place and run it again).", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("matlens: interrupted", file=sys.stderr)
        return 130


def _quiet_stdout() -> None:
    """If stdout itself failed, point it at /dev/null so the exit flush cannot fail again."""
    try:
        sys.stdout.flush()
    except OSError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


if __name__ == "__main__":
    sys.exit(main())

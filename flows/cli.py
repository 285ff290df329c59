"""`matlens`: one command with subcommands. Bad input is one sentence and exit status 2."""

from __future__ import annotations

import argparse
import json
import sys
from datetime import datetime, timezone
from pathlib import Path

from .errors import UserError
from .session import SESSION_FILE, Session


def _log_paths(arg: str) -> list[Path]:
    """A LOG argument: an .mcap file, a session folder (with all its runs) or a run folder."""
    p = Path(arg)
    if p.is_dir():
        if (p / SESSION_FILE).is_file():
            s = Session(p)
            return s.log() + [f for run in s.runs() for f in s.sidecars(run)]
        files = sorted(p.glob("*.mcap"))
        if not files:
            raise UserError(f"{p} holds no {SESSION_FILE} and no .mcap files; give a session, a run folder or an .mcap file.")
        return files
    return [p]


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


def print_summary(s: dict, out=sys.stdout) -> None:
    span = (s["end_ns"] - s["start_ns"]) / 1e9 if s["start_ns"] is not None else 0.0
    state = "complete" if s["complete"] else "INCOMPLETE"
    print(f"{s['path']}  {_fmt_bytes(s['bytes'])}  profile {s['profile'] or '-'}  {state}  "
          f"{s['messages']} messages  {s.get('chunks', 0)} chunks", file=out)
    print(f"  span {span:.3f} s  {_fmt_time(s['start_ns'])} .. {_fmt_time(s['end_ns'])} UTC", file=out)
    if s["problem"]:
        print(f"  problem: {s['problem']}", file=out)
    if s["channels"]:
        w_topic = max(len(c["topic"]) for c in s["channels"])
        w_type = max(len(c["type"]) for c in s["channels"])
        print(f"  {'topic':<{w_topic}}  {'type':<{w_type}}  {'count':>7}  {'rate Hz':>8}  {'span s':>8}", file=out)
        for c in s["channels"]:
            rate = f"{c['rate_hz']:.2f}" if c["rate_hz"] else "-"
            cspan = f"{(c['end_ns'] - c['start_ns']) / 1e9:.3f}" if c["start_ns"] is not None else "-"
            print(f"  {c['topic']:<{w_topic}}  {c['type']:<{w_type}}  {c['count']:>7}  {rate:>8}  {cspan:>8}", file=out)
    prov = s["provenance"]
    if prov:
        print(f"  provenance: stage {prov.get('stage', '?')} v{prov.get('stage_version', '?')}, "
              f"code {prov.get('code_version', '?')}, {prov.get('frames', '?')} frames in "
              f"{float(prov.get('seconds', 0)):.2f} s", file=out)
        if prov.get("params"):
            print(f"    params: {json.dumps(prov['params'], sort_keys=True)}", file=out)
        for name, digest in (prov.get("inputs") or {}).items():
            print(f"    input: {name} {digest}", file=out)


def cmd_info(args) -> int:
    from .mcaplog import summarize

    paths = [p for arg in args.logs for p in _log_paths(arg)]
    summaries = [summarize(p) for p in paths]
    if args.json:
        json.dump(summaries, sys.stdout, indent=2)
        print()
    else:
        for s in summaries:
            print_summary(s)
    return 0


def cmd_repair(args) -> int:
    from .mcaplog import repair

    result = repair(args.src, args.output)
    tail = f" (input: {result['stop']})" if result["stop"] else ""
    print(f"wrote {args.output}: {result['messages']} messages from {result['chunks']} complete chunks{tail}")
    return 0


def cmd_bundle(args) -> int:
    from .mcaplog import bundle

    session = Session.open(args.session)
    n = bundle(session.log(args.run), Path(args.output))
    print(f"wrote {args.output}: {n} messages from {session.name} and run {args.run}")
    return 0


def cmd_simulate(args) -> int:
    from .simulate import simulate

    path = simulate(Path(args.out), args.room, args.frames, args.seed, args.width, args.height, args.fps,
                    args.voxel_size)
    print(f"wrote {path}")
    return 0


def cmd_run(args) -> int:
    from .flowdef import load_flow
    from .runner import run_flow

    session = Session.open(args.session)
    flow = load_flow(args.flow, args.set)
    report = run_flow(session, flow, args.run or flow.name, force=args.force, workers=args.workers)
    for name, st in report["stages"].items():
        extra = f"{st['frames']} frames in {st['seconds']:.1f} s" if st["status"] == "run" else f"from {st['from']}"
        print(f"  {name:<12} {st['status']:<7} {extra}" + (f"  warnings: {'; '.join(st['warnings'])}" if st["warnings"] else ""))
    print(f"run {report['run']} of {session.name}: {report['seconds']:.1f} s, sidecars in {session.run_dir(report['run'])}")
    return 0


def cmd_runs(args) -> int:
    from .runner import list_runs

    session = Session.open(args.session)
    rows = list_runs(session)
    if args.json:
        json.dump(rows, sys.stdout, indent=2)
        print()
        return 0
    if not rows:
        print(f"{session.name} has no runs yet (start one with `matlens run {args.session}`)")
    for r in rows:
        stages = ", ".join(f"{k} ({v})" for k, v in r["stages"].items()) or "-"
        secs = f"{r['seconds']:.1f} s" if r["seconds"] is not None else r["state"]
        print(f"{r['run']:<16} {r['finished'] or '-':<26} flow {r['flow']:<12} {secs:>9}  {stages}")
    return 0


def cmd_view(args) -> int:
    from .view import view

    target = Path(args.target)
    out = Path(args.output) if args.output else None
    if out is None and not (args.spawn or args.web):
        if target.is_file():
            out = target.with_suffix(".rrd")
        else:
            base = Session.open(target)
            out = (base.run_dir(args.run[-1]) if args.run else base.root) / ("-".join(args.run or ["session"]) + ".rrd")
    result = view(str(target), args.run, out, args.spawn, args.web, args.port, args.topics, args.start, args.end)
    for topic, why in sorted(result["skipped"].items()):
        print(f"  not shown: {topic} ({why})")
    if out is not None and not (args.spawn or args.web):
        print(f"wrote {out}; open it with: .venv/bin/rerun {out}")
    elif args.web:
        import time

        try:
            while True:
                time.sleep(1)
        except KeyboardInterrupt:
            pass
    return 0


def cmd_import(args) -> int:
    from .ingest import import_source

    result = import_source(Path(args.src), Path(args.out), args.intrinsics, colour_topic=args.color_topic,
                           depth_topic=args.depth_topic, info_topic=args.info_topic)
    extra = f", {result['frames_without_pose']} without ground-truth pose" if result["frames_without_pose"] else ""
    print(f"wrote {result['path']}: {result['frames']} frame pairs{extra}")
    return 0


def cmd_demo(args) -> int:
    from .demo import demo

    return demo(Path(args.out))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="matlens", description="RGB-D material mapping as an MCAP dataflow.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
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
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("import", help="a TUM RGB-D folder or a ROS 1/2 bag or MCAP recording as a session")
    p.add_argument("src")
    p.add_argument("out", help="session folder to create")
    p.add_argument("--intrinsics", help="fx,fy,cx,cy when the folder name does not tell the TUM camera")
    p.add_argument("--color-topic", help="colour image topic of a bag (found automatically for realsense-ros)")
    p.add_argument("--depth-topic", help="depth aligned to colour")
    p.add_argument("--info-topic", help="colour camera info")
    p.set_defaults(func=cmd_import)

    p = sub.add_parser("run", help="execute a flow over a session, writing one sidecar per stage")
    p.add_argument("session")
    p.add_argument("--flow", default="default", help="a flow name (flows/*.toml) or a .toml file")
    p.add_argument("--run", help="run name (default: the flow's name)")
    p.add_argument("--set", action="append", default=[], metavar="STAGE.PARAM=VALUE", help="override a parameter")
    p.add_argument("--force", action="store_true", help="rerun every stage, reusing nothing")
    p.add_argument("--workers", type=int, default=1, help="worker processes for stateless stages")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("runs", help="list the runs of a session")
    p.add_argument("session")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_runs)

    p = sub.add_parser("view", help="a session, its runs or any .mcap as a Rerun recording")
    p.add_argument("target", help="a session folder or an .mcap file")
    p.add_argument("--run", action="append", default=[], help="a run to show (twice: side by side)")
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
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("repair", help="recover every complete chunk of a cut MCAP file into a valid one")
    p.add_argument("src")
    p.add_argument("-o", "--output", required=True)
    p.set_defaults(func=cmd_repair)

    p = sub.add_parser("bundle", help="merge a session and a run into one self-contained MCAP")
    p.add_argument("session")
    p.add_argument("run")
    p.add_argument("-o", "--output", required=True)
    p.set_defaults(func=cmd_bundle)

    p = sub.add_parser("demo", help="the main job end to end on a synthetic session")
    p.add_argument("out", nargs="?", default="recordings/demo")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args) or 0
    except UserError as exc:
        if args.debug:
            raise
        print(f"matlens: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("matlens: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

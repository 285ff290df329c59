"""`make demo`: the main job end to end on the built-in synthetic session: simulate -> run the
default flow (detect -> material -> slam -> map) -> info -> eval against the ground truth ->
a Rerun recording to open."""

from __future__ import annotations

from pathlib import Path

from matlens.flows.analysis.eval import evaluate
from matlens.flows.report.tables import format_report, format_summary
from matlens.flows.pipeline.flowdef import load_flow
from matlens.flows.log.summary import summarize
from matlens.flows.pipeline.runner import run_flow
from matlens.flows.log.session import SESSION_FILE, Session
from matlens.flows.sim.simulate import simulate
from matlens.flows.report.view import open_hint, view

DEMO_ROOM, DEMO_FRAMES, DEMO_SEED = "conference", 300, 0


def demo(out: Path) -> int:

    if (out / SESSION_FILE).exists():
        print(f"using the existing session {out} (delete it to simulate afresh)")
    else:
        simulate(out, DEMO_ROOM, DEMO_FRAMES, DEMO_SEED)
    session = Session.open(out)
    report = run_flow(session, load_flow("default"), "default", workers=2)
    for name, st in report["stages"].items():
        print(f"  {name}: {st['status']}, {st['frames']} frames")
    for path in session.log("default"):
        print(format_summary(summarize(path)))
    print(format_report(evaluate(out, "default")))
    rrd = session.run_dir("default") / "demo.rrd"
    view(str(out), ["default"], rrd)
    print(f"\nwrote the Rerun recording {rrd}\n{open_hint(rrd)}")
    return 0

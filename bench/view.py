"""Viewer speed and size: seconds to write the .rrd of a 300-frame 640x480 session with its run,
against `rerun mcap convert` of the same session.mcap (target ratio >= 0.5: matlens logs more), and
the .rrd's bytes against the raw session.mcap's (target <= 0.15: colour JPEG, depth PNG); and what
the inventory (at each map snapshot) and the false labels cost, against a view without them."""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from matlens.flows.pipeline.flowdef import load_flow  # noqa: E402
from matlens.flows.pipeline.runner import run_flow  # noqa: E402
from matlens.flows.log.session import Session  # noqa: E402
from matlens.flows.sim.simulate import simulate  # noqa: E402
from matlens.flows.report.view import Viewer, view  # noqa: E402

FRAMES = 300


def main() -> None:
    rerun = shutil.which("rerun", path=str(ROOT / ".venv" / "bin")) or shutil.which("rerun")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "s"
        simulate(root, "conference", FRAMES, seed=0, quiet=True)
        session = Session.open(root)
        run_flow(session, load_flow("default"), "default", workers=2, quiet=True)
        t0 = time.perf_counter()
        subprocess.run([rerun, "mcap", "convert", str(session.mcap), "-o", str(Path(tmp) / "convert.rrd")],
                       check=True, capture_output=True)
        convert = time.perf_counter() - t0
        t0 = time.perf_counter()
        view(str(root), ["default"], Path(tmp) / "view.rrd")
        ours = time.perf_counter() - t0
        drawings = (Viewer._inventory, Viewer._false_labels)
        Viewer._inventory = Viewer._false_labels = lambda self, state, rec: None
        t0 = time.perf_counter()
        view(str(root), ["default"], Path(tmp) / "plain.rrd")
        plain = time.perf_counter() - t0
        Viewer._inventory, Viewer._false_labels = drawings
        sizes = [(Path(tmp) / n).stat().st_size / 1e6 for n in ("convert.rrd", "view.rrd", "plain.rrd")]
        raw = session.mcap.stat().st_size / 1e6
    print(f"view: {FRAMES} frames 640x480 with a default run; session.mcap {raw:.1f} MB")
    print(f"rerun mcap convert  {convert:6.2f} s  ({sizes[0]:.1f} MB)")
    print(f"matlens view        {ours:6.2f} s  ({sizes[1]:.1f} MB)   ratio {convert / ours:.2f} (target >= 0.5)")
    print(f"without the inventory and false labels {plain:6.2f} s  ({sizes[2]:.1f} MB)   with them: ratio "
          f"{ours / plain:.2f}")
    print(f".rrd / session.mcap {sizes[1] / raw:.3f} (target <= 0.15), {sizes[1] / (FRAMES / 30):.2f} MB per second of log")


if __name__ == "__main__":
    main()

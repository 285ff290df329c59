"""Runner overhead over a 300-frame 640x480 session, against the log reader alone.

Two pass-through stages, each timed against reading and decoding the same channels with the
log reader (best of 3 each):
- `pose`: joins colour, depth and the ground-truth pose per frame and republishes the pose
  (the shape of SLAM's pass-through mode); target ratio >= 0.8.
- `relay`: republishes every colour image, so the sidecar holds a second copy of 270 MB of
  images: this one is bound by encoding and writing, and shown for scale.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from matlens.flows.pipeline.flowdef import load_flow  # noqa: E402
from matlens.flows.log.reader import LogReader  # noqa: E402
from matlens.flows.pipeline.runner import run_flow  # noqa: E402
from matlens.flows.log.session import Session  # noqa: E402
from matlens.schemas.topics import COLOR, DEPTH  # noqa: E402
from matlens.flows.sim.simulate import simulate  # noqa: E402
from matlens.stages.base import Input, Output, Stage  # noqa: E402

FRAMES, TARGET = 300, 0.8
POSE = "/groundtruth/pose"


class PosePassThrough(Stage):
    name = "pose"
    stateless = True

    def inputs(self):
        return [Input(COLOR, trigger=True), Input(DEPTH), Input(POSE)]

    def outputs(self):
        return {"/bench/pose": "geometry_msgs/msg/PoseStamped"}

    def process(self, frame):
        return [Output("/bench/pose", frame.messages[POSE])]


def best(fn, n=3) -> float:
    times = []
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "s"
        simulate(root, "office", FRAMES, seed=2, quiet=True)
        session = Session.open(root)
        flows = {"pose": ('[stages.pose]\nuses = "bench.runner:PosePassThrough"\n', [COLOR, DEPTH, POSE]),
                 "relay": (f'[stages.relay]\nsource = "{COLOR}"\n', [COLOR])}
        print(f"runner: pass-through stages over {FRAMES} frames 640x480, best of 3")
        for name, (text, topics) in flows.items():
            path = Path(tmp) / f"{name}.toml"
            path.write_text(text)
            read = best(lambda i: sum(1 for _ in LogReader([session.mcap]).decoded(topics=topics)))
            run = best(lambda i: run_flow(session, load_flow(str(path)), f"{name}{i}", force=True, quiet=True))
            target = f"(target >= {TARGET})" if name == "pose" else "(bound by writing a copy of the images)"
            print(f"{name:<6} reader {FRAMES / read:7.1f} frames/s   runner {FRAMES / run:7.1f} frames/s   "
                  f"ratio {read / run:.2f} {target}")


if __name__ == "__main__":
    main()

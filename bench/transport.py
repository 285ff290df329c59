"""Image transports: session bytes per second of recording, raw against compressed at a few JPEG
qualities, on a simulated session and on real TUM frames; with --eval, the default flow's
figures on each (material per object, map voxel accuracy, ATE) against the raw session's.

The anchor is the raw session of the same frames, measured in the same run: every line prints
its ratio to it. Compressed sessions are made by `import --transport compressed` of the raw one
(the same encoder `simulate --transport compressed` uses; the images are identical).

    python bench/transport.py [--session S] [--frames 300] [--qualities 95,90,75] [--eval] [--out DIR]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from matlens.flows.analysis.eval import evaluate  # noqa: E402
from matlens.flows.log.reader import LogReader  # noqa: E402
from matlens.flows.log.session import Session  # noqa: E402
from matlens.flows.log.summary import channel_counts  # noqa: E402
from matlens.flows.pipeline.flowdef import load_flow  # noqa: E402
from matlens.flows.pipeline.runner import run_flow  # noqa: E402
from matlens.flows.sim.render import RENDERER_VERSION  # noqa: E402
from matlens.flows.sim.simulate import simulate  # noqa: E402
from matlens.flows.sources.ingest import import_source  # noqa: E402
from matlens.schemas import messages  # noqa: E402
from matlens.schemas.topics import COLOR, DEPTH, image_topic  # noqa: E402
from matlens.stages.images import camera_images, image_array  # noqa: E402

TUM = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "tum_fr1_rpy_head30"


def seconds_of(session: Path) -> float:
    """The recorded span of a session, one frame period included."""
    counts = channel_counts(session / "session.mcap")
    t = [m.log_time for m in LogReader([session / "session.mcap"]).messages([image_topic(COLOR, counts)])]
    return (t[-1] - t[0]) / 1e9 * len(t) / max(len(t) - 1, 1)


def sessions(raw: Path, qualities: list[int], root: Path) -> dict[str, Path]:
    out = {"raw": raw}
    for q in qualities:
        dst = root / f"{raw.name}-jpeg{q}"
        if not (dst / "session.mcap").is_file():
            import_source(raw / "session.mcap" if (raw / "session.mcap").is_file() else raw, dst, quiet=True,
                          transport="compressed", jpeg_quality=q)
        out[f"compressed q{q}"] = dst
    return out


def bytes_table(name: str, found: dict[str, Path]) -> None:
    secs = seconds_of(found["raw"])
    anchor = (found["raw"] / "session.mcap").stat().st_size
    print(f"\n{name}: {secs:.1f} s of recording")
    print(f"{'transport':<16} {'MB':>8} {'MB/s':>8} {'vs raw':>8}")
    for label, path in found.items():
        size = (path / "session.mcap").stat().st_size
        print(f"{label:<16} {size / 1e6:8.1f} {size / secs / 1e6:8.2f} {size / anchor:8.3f}")


def codec_speed(raw: Path, quality: int, frames: int = 30) -> None:
    """ms per frame to encode and decode one colour + depth pair, against the raw Image messages."""
    pairs, f = [], {}
    for m, obj in LogReader([raw / "session.mcap"]).decoded([COLOR, DEPTH]):
        f[m.topic] = np.array(image_array(obj))
        if len(f) == 2:
            pairs.append((f[COLOR], f[DEPTH]))
            f = {}
        if len(pairs) == frames:
            break
    hdr = messages.header(0, "x")
    timing = {}
    for transport in ("raw", "compressed"):
        t0 = time.perf_counter()
        encoded = [camera_images(hdr, rgb, depth, transport, quality) for rgb, depth in pairs]
        t1 = time.perf_counter()
        for msgs in encoded:
            for _, _, msg in msgs:
                np.asarray(image_array(msg)).sum()
        timing[transport] = ((t1 - t0) / len(pairs) * 1000, (time.perf_counter() - t1) / len(pairs) * 1000)
    print(f"\ncodec, one colour + depth pair ({len(pairs)} pairs, one core): encode / decode ms per frame")
    for transport, (enc, dec) in timing.items():
        print(f"{transport:<16} {enc:8.2f} {dec:8.2f}   decode vs raw {dec / max(timing['raw'][1], 1e-9):6.1f}x")


def eval_table(found: dict[str, Path]) -> None:
    rows = {}
    for label, path in found.items():
        session = Session.open(path)
        t0 = time.time()
        run_flow(session, load_flow("default"), "default", workers=2, quiet=True)
        r = evaluate(path, "default")
        rows[label] = {"run s": time.time() - t0, "material/object": r["material"]["object_accuracy"],
                       "voxel acc": r["map"]["voxels"]["accuracy"], "ATE mm": r["poses"]["ate_m"]["rmse"] * 1000,
                       "AP50": r["detection"]["all"]["ap50"],
                       "objects": {o["id"]: o["predicted"] for o in r["material"]["objects"]}}
    base = rows["raw"]
    print("\ndefault flow on each (delta to raw in brackets)")
    print(f"{'transport':<16} {'material/object':>18} {'voxel acc':>16} {'ATE mm':>16} {'AP50':>16} {'same labels':>12} {'run s':>7}")
    for label, r in rows.items():
        cells = [f"{r[k]:.3f} ({r[k] - base[k]:+.3f})" for k in ("material/object", "voxel acc", "ATE mm", "AP50")]
        same = sum(r["objects"].get(k) == v for k, v in base["objects"].items())
        print(f"{label:<16} {cells[0]:>18} {cells[1]:>16} {cells[2]:>16} {cells[3]:>16} "
              f"{same:>5}/{len(base['objects']):<6} {r['run s']:7.1f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--session", type=Path, help="a raw session (default: simulate the demo's conference drive)")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--qualities", default="95,90,75")
    ap.add_argument("--eval", action="store_true", help="run the default flow on each and compare the figures")
    ap.add_argument("--out", type=Path, help="keep the sessions here (default: a temporary folder)")
    args = ap.parse_args()
    qualities = [int(q) for q in args.qualities.split(",")]
    root = args.out or Path(tempfile.mkdtemp(prefix="matlens-transport-"))
    try:
        raw = args.session
        if raw is None:
            raw = root / f"conference-{args.frames}-r{RENDERER_VERSION}"
            if not (raw / "session.mcap").is_file():
                simulate(raw, "conference", args.frames, 0, quiet=True)
        found = sessions(raw, qualities, root)
        bytes_table(f"simulated {raw.name}", found)
        codec_speed(raw, qualities[0])
        if TUM.is_dir():
            tum_raw = root / "tum_fr1_rpy_head30"
            if not (tum_raw / "session.mcap").is_file():
                import_source(TUM, tum_raw, quiet=True)
            bytes_table("real TUM fr1/rpy (30 frames)", sessions(tum_raw, qualities, root))
        if args.eval:
            eval_table(found)
    finally:
        if args.out is None:
            shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

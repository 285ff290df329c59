"""`make demo`: the longest end-to-end path that exists, on the built-in synthetic session."""

from __future__ import annotations

from pathlib import Path

from .mcaplog import summarize
from .session import SESSION_FILE
from .simulate import simulate

DEMO_ROOM, DEMO_FRAMES, DEMO_SEED = "conference", 300, 0


def demo(out: Path) -> int:
    from .cli import print_summary

    if (out / SESSION_FILE).exists():
        print(f"using the existing session {out} (delete it to simulate afresh)")
    else:
        simulate(out, DEMO_ROOM, DEMO_FRAMES, DEMO_SEED)
    print_summary(summarize(out / SESSION_FILE))
    return 0

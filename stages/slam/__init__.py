"""RGB-D SLAM for the rover (keyframe tracking, rover constraints, loop closure, pose graph) or
pose pass-through; the stage is `Slam`, its parts are the modules beside it (DESIGN.md)."""

from .stage import Slam

__all__ = ["Slam"]

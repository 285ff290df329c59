"""Flows: TOML files naming the stages to run and their parameters.

```toml
description = "what this flow is for"
[stages.detect]            # the section name is the stage's name in the run (its sidecar name)
uses = "detect"            # optional: a built-in stage or package.module:Class (default: the name)
backend = "depth"          # parameters; anything unset takes the stage's default
```

`--set stage.param=value` overrides any parameter. A resolved flow lists every parameter of
every stage; it is what `runs/<run>/flow.toml` records.
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass
from pathlib import Path

from matlens.stages.base import Stage, StageError, stage_class

from matlens.flows.errors import FlowError

FLOWS_DIR = Path(__file__).resolve().parents[1]  # the shipped flow files sit in matlens.flows


@dataclass
class StageSpec:
    name: str
    uses: str
    stage: Stage

    @property
    def params(self) -> dict:
        return dict(self.stage.config)


@dataclass
class Flow:
    name: str
    description: str
    stages: list[StageSpec]

    def to_toml(self, extra: dict[str, str] | None = None) -> str:
        lines = [f"# matlens flow {self.name}, fully resolved"]
        for k, v in {"flow": self.name, "description": self.description, **(extra or {})}.items():
            lines.append(f"{k} = {_toml(v)}")
        for spec in self.stages:
            lines += ["", f"[stages.{spec.name}]", f"uses = {_toml(spec.uses)}",
                      f"version = {_toml(spec.stage.version)}"]
            lines += [f"{k} = {_toml(v)}" for k, v in spec.params.items()]
        return "\n".join(lines) + "\n"


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return json.dumps(str(v))  # a JSON string is a valid TOML basic string


def flow_path(ref: str) -> Path:
    """A flow given by file path, or by name of one of the flows shipped in flows/."""
    p = Path(ref)
    if p.suffix == ".toml" and p.is_file():
        return p
    shipped = FLOWS_DIR / f"{ref}.toml"
    if shipped.is_file():
        return shipped
    names = ", ".join(sorted(x.stem for x in FLOWS_DIR.glob("*.toml")))
    raise FlowError(f"no flow {ref!r}: give a .toml file or one of the shipped flows ({names}).")


def load_flow(ref: str, overrides: list[str] = ()) -> Flow:
    path = flow_path(ref)
    try:
        raw = tomllib.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise FlowError(f"{path} is not UTF-8 text (byte {exc.start} is not); a flow is a TOML file.") from None
    except tomllib.TOMLDecodeError as exc:
        raise FlowError(f"{path} is not valid TOML ({exc}); fix the file.") from None
    except OSError as exc:
        raise FlowError(f"cannot read {path} ({exc.strerror}).") from None
    sections = raw.get("stages")
    if not isinstance(sections, dict) or not sections:
        raise FlowError(f"{path} has no [stages.<name>] sections; a flow needs at least one stage.")
    bad = [name for name, body in sections.items() if not isinstance(body, dict)]
    if bad:
        raise FlowError(f"{path}: stages.{bad[0]} must be a [stages.{bad[0]}] table of parameters, not "
                        f"{type(sections[bad[0]]).__name__} {sections[bad[0]]!r}.")
    values = {name: dict(body) for name, body in sections.items()}
    for item in overrides:
        key, eq, value = item.partition("=")
        stage_name, dot, param = key.strip().partition(".")
        if not eq or not dot or not param:
            raise FlowError(f"--set {item!r} must look like stage.param=value.")
        if stage_name not in values:
            raise FlowError(f"--set {item!r}: flow {path.stem} has no stage {stage_name!r} (its stages: {', '.join(values)}).")
        values[stage_name][param] = value
    specs = []
    try:
        for name, body in values.items():
            uses = str(body.pop("uses", name))
            body.pop("version", None)  # a resolved flow.toml can be run again as a flow
            specs.append(StageSpec(name, uses, stage_class(uses)(**body)))
    except StageError as exc:
        raise FlowError(f"flow {path.stem}: {exc}.") from None
    return Flow(str(raw.get("flow", path.stem)), str(raw.get("description", "")), specs)

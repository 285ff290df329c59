"""Writing report files: JSON and Markdown (with plots), atomically, one sentence on failure."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from matlens.flows.errors import ReportError
from matlens.flows.log.session import check_output, write_atomic


def write_reports(report: dict, text_fn, json_path: str | None, markdown_path: str | None, plots_fn=None) -> None:
    """`json_path` "-": the JSON on standard output."""
    for target in (json_path, markdown_path):
        if target and target != "-":
            check_output(target)
    try:
        if json_path == "-":
            print(json.dumps(report, indent=2, default=_jsonable))
        elif json_path:
            write_atomic(Path(json_path), json.dumps(report, indent=2, default=_jsonable) + "\n")
        if markdown_path:
            md = Path(markdown_path)
            body = text_fn(report, markdown=True)
            if plots_fn is not None:
                body += plots_fn(report, md)
            write_atomic(md, body)
    except OSError as exc:
        raise ReportError(f"cannot write the report: {exc.strerror or exc} ({exc.filename or json_path or markdown_path}); "
                        "give a path in a folder that exists and is writable.") from None


def _jsonable(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))

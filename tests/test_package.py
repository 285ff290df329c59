"""The wheel is the product: built from this checkout, it holds the three packages under one
`matlens` namespace with the shipped models, flows and message definitions, and it works from
a folder outside the checkout without the source tree."""

from __future__ import annotations

import site
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "--no-build-isolation",
                           "-q", "-w", str(out)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    return next(out.glob("matlens-*.whl"))


def test_the_wheel_holds_one_namespace_with_models_flows_and_msg_files(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    assert {n.split("/")[0] for n in names} == {"matlens", f"{wheel.name.split('-')[0]}-{wheel.name.split('-')[1]}.dist-info"}
    for shipped in ("matlens/flows/models/material.npz", "matlens/flows/models/material-late.npz",
                    "matlens/flows/default.toml", "matlens/flows/late-fusion.toml",
                    "matlens/schemas/msg/matlens_msgs/MaterialArray.msg", "matlens/schemas/msg/sensor_msgs/Image.msg",
                    "matlens/stages/slam/__init__.py" if any(n.startswith("matlens/stages/slam/") for n in names)
                    else "matlens/stages/slam.py"):
        assert shipped in names
    assert not any(n.startswith(("schemas/", "stages/", "flows/", "tests/", "bench/")) for n in names)


def test_the_installed_wheel_runs_outside_the_checkout(wheel, tmp_path):
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target), str(wheel)],
                   check=True, capture_output=True)
    # -S: no site hooks, so the checkout's editable install is out of the way; the dependencies
    # come from this environment's site-packages, matlens only from the installed wheel.
    env = {"PYTHONPATH": f"{target}:{site.getsitepackages()[0]}", "PATH": "/usr/bin:/bin"}
    script = ("import importlib.util, matlens.flows.cli as cli\n"
              "from matlens.flows.log.session import code_version, shipped_file\n"
              "from matlens.flows.pipeline.flowdef import load_flow\n"
              "from matlens.stages.materialnet import load\n"
              "print(cli.__file__)\n"
              "print(code_version())\n"
              "print(type(load(shipped_file('models/material.npz').read_bytes())).__name__)\n"
              "print(load_flow('default').name)\n"
              "print([importlib.util.find_spec(n) for n in ('flows', 'stages', 'schemas')])\n")
    proc = subprocess.run([sys.executable, "-S", "-c", script], capture_output=True, text=True, cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0].startswith(str(target))
    assert "+" not in lines[1]  # the package version, no git revision outside a checkout
    assert lines[2] == "Model" and lines[3] == "default" and lines[4] == "[None, None, None]"
    proc = subprocess.run([sys.executable, "-S", "-m", "matlens.flows.cli", "simulate", "s", "--frames", "3",
                           "--width", "160", "--height", "120"], capture_output=True, text=True, cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "s" / "session.mcap").is_file()

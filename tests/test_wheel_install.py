"""The package stands on its own once installed: the built wheel carries every package of the checkout, the named
worlds and the default configs; its base requirements are what an onboard computer needs (no torch, no plotting);
and a fresh venv holding only the wheel and its `sitl` extra flies `swarm-sitl --world world1 --episodes 1` from a
folder outside the checkout.

Slow on purpose (one wheel build, one fresh venv, one SITL episode: about a minute here, most of it pip); pip
fetches the dependencies from the configured index."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "policies" / "pretrained" / "acmasac"
PACKAGE_DIRS = ("sim", "policies", "swarm_bridge")  # plus configs/, installed as swarm_configs
BUILD_INPUTS = ("pyproject.toml", "README.md", "LICENSE", "configs", *PACKAGE_DIRS)
NOT_ONBOARD = {"torch", "onnx", "matplotlib", "tensorboard", "tqdm", "pettingzoo", "gymnasium", "pytest", "mavsdk",
               "mavproxy"}


def _clean_env() -> dict[str, str]:
    """The environment without anything that would point Python back at the checkout or its venv."""
    return {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}


def _run(argv: list[str], cwd: Path, timeout: float = 300.0) -> subprocess.CompletedProcess:
    proc = subprocess.run(argv, cwd=cwd, env=_clean_env(), capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"{' '.join(argv)} exited {proc.returncode}:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}"
    return proc


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The wheel pip builds from a copy of the checkout (a build in place could pick up stale build/ files)."""
    src = tmp_path_factory.mktemp("src")
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "pretrained", "*.egg-info")
    for name in BUILD_INPUTS:
        path = ROOT / name
        if path.is_dir():
            shutil.copytree(path, src / name, ignore=ignore)
        else:
            shutil.copy2(path, src / name)
    dist = tmp_path_factory.mktemp("dist")
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist), str(src)], cwd=dist)
    wheels = sorted(dist.glob("swarm_bridge-*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


def _metadata(wheel: Path) -> list[str]:
    with zipfile.ZipFile(wheel) as zf:
        name = next(n for n in zf.namelist() if n.endswith(".dist-info/METADATA"))
        return zf.read(name).decode().splitlines()


def test_wheel_carries_every_package_and_the_configs(wheel):
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
    in_wheel = {n.rsplit("/", 1)[0] for n in names if n.endswith("/__init__.py")}
    in_checkout = {str(p.parent.relative_to(ROOT)) for d in PACKAGE_DIRS for p in (ROOT / d).rglob("__init__.py")}
    missing = in_checkout - in_wheel
    assert not missing, f"packages missing from the wheel (add them to [tool.setuptools] packages): {sorted(missing)}"
    assert "swarm_configs" in in_wheel
    for folder in ("worlds", "train", "swarm"):
        shipped = {n for n in names if n.startswith(f"swarm_configs/{folder}/") and n.endswith(".toml")}
        on_disk = {f"swarm_configs/{folder}/{p.name}" for p in (ROOT / "configs" / folder).glob("*.toml")}
        assert on_disk and shipped == on_disk, f"configs/{folder}: wheel has {sorted(shipped)}, checkout {sorted(on_disk)}"
    assert not any(n.endswith(".onnx") or "/pretrained/" in n for n in names)  # policies are not package data


def test_base_requirements_are_the_onboard_set(wheel):
    meta = _metadata(wheel)
    requires = [line.split(":", 1)[1].strip() for line in meta if line.startswith("Requires-Dist:")]
    base = {_dist_name(r) for r in requires if "extra ==" not in r}
    assert {"numpy", "pymavlink", "eclipse-zenoh", "onnxruntime"} <= base
    assert not base & NOT_ONBOARD, f"the base install pulls in {sorted(base & NOT_ONBOARD)}"
    sitl = {_dist_name(r) for r in requires if "extra ==" in r and r.split("extra ==")[1].strip(" '\"") == "sitl"}
    assert sitl == {"matplotlib"}, sitl
    assert "Provides-Extra: sitl" in meta


def _dist_name(requirement: str) -> str:
    name = requirement.split(";")[0].strip()
    for sep in "<>=!~[ (":
        name = name.split(sep)[0]
    return name.lower().replace("_", "-")


@pytest.mark.timeout(900)
def test_fresh_venv_flies_sitl_from_outside_the_checkout(wheel, tmp_path):
    assert ROOT not in tmp_path.parents
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", str(venv)], cwd=tmp_path)
    py, bindir = venv / "bin" / "python", venv / "bin"
    _run([str(py), "-m", "pip", "install", "-q", "-c", str(ROOT / "constraints.txt"), f"{wheel}[sitl]"], cwd=tmp_path,
         timeout=600)
    where = _run([str(py), "-c", "import sim, swarm_bridge, swarm_configs; from sim.worlds import WORLD_DIR; "
                  "print(sim.__file__); print(swarm_bridge.__file__); print(WORLD_DIR)"], cwd=tmp_path)
    for line in where.stdout.split():
        assert Path(line).is_relative_to(venv), f"{line} is not from the fresh venv"
    torch = subprocess.run([str(py), "-c", "import torch"], cwd=tmp_path, capture_output=True)
    assert torch.returncode != 0, "torch was installed by the wheel or its sitl extra"

    work = tmp_path / "elsewhere"
    work.mkdir()
    out = work / "sitl"
    argv = [str(bindir / "swarm-sitl"), "--world", "world1", "--episodes", "1", "--policy", str(SHIPPED), "--speed", "5",
            "--out", str(out), "--quiet"]
    proc = subprocess.run(argv, cwd=work, env=_clean_env(), capture_output=True, text=True, timeout=300)
    if proc.returncode != 0:  # say which episode error it was, not just the exit code
        errors = json.loads((out / "summary.json").read_text())["errors"] if (out / "summary.json").exists() else None
        pytest.fail(f"swarm-sitl exited {proc.returncode}; errors {errors}\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}")
    line = json.loads(proc.stdout.strip().splitlines()[-1])
    assert line["world"] == "world1" and line["episodes"] == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["errors"] == [] and summary["episodes"] == 1
    record = summary["records"][0]
    assert record["error"] is None and record["length"] > 0 and record["outcome_name"] != "running"
    assert 0.0 <= record["fkr"] <= 1.0
    assert (out / "metrics.png").stat().st_size > 0  # the sitl extra's matplotlib drew it
    assert len(list((out / "episodes").glob("000_seed*/trajectory.png"))) == 1

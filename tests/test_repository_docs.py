"""The repository documents itself: nothing in it refers to files outside it, every link of README.md and docs/
resolves inside it, the docs/ pages name what the code defines (world keys, reward constants, graph inputs, mode
numbers, type masks, bus flags), and LICENSE is the Apache-2.0 text pyproject.toml declares."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import struct
import tomllib
from pathlib import Path

import pytest

from sim import rewards
from sim.policy_manifest import FOLLOWER_INPUTS, FORMAT, LEADER_INPUTS, VERSION
from sim.worlds import WorldConfig
from swarm_bridge import payload
from swarm_bridge.agent import State
from swarm_bridge.modes import ARDUCOPTER_MODES, PX4_MODES
from swarm_bridge.setpoints import MASK_ACCEL_YAW_RATE, MASK_VELOCITY_YAW_RATE

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
SKIP_DIRS = {".git", ".venv", "runs", "build", "dist", "__pycache__", ".pytest_cache"}
# Spelled in pieces so that this file does not match what it looks for.
OUTSIDE = re.compile("|".join([r"\.\./" + "shared", "shared" + "/", *(name + r"\.md" for name in ("SPEC", "MAVLINK", "DESIGN")),
                               r"\bissue" + r"[ -][0-9]"]))
LINK = re.compile(r"\]\(([^)\s]+)\)")


def _files(suffixes: tuple[str, ...]) -> list[Path]:
    out = []
    for dirpath, dirnames, filenames in os.walk(ROOT):
        dirnames[:] = [d for d in dirnames if d not in SKIP_DIRS and not d.endswith(".egg-info")]
        out += [Path(dirpath) / f for f in filenames if f.endswith(suffixes)]
    return out


def test_nothing_refers_to_files_outside_the_repository():
    hits = []
    for path in _files((".py", ".md", ".toml", ".sh")):
        for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            if OUTSIDE.search(line):
                hits.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not hits, "references outside the repository:\n" + "\n".join(hits)


@pytest.mark.parametrize("page", [ROOT / "README.md", *sorted(DOCS.glob("*.md"))], ids=lambda p: p.name)
def test_every_link_resolves_inside_the_repository(page):
    for target in LINK.findall(page.read_text()):
        if target.startswith(("http://", "https://", "mailto:", "#")):
            continue
        resolved = (page.parent / target.split("#", 1)[0]).resolve()
        assert resolved.is_relative_to(ROOT), f"{page.name}: {target} points outside the repository"
        assert resolved.exists(), f"{page.name}: {target} does not exist"


def test_docs_index_lists_every_page():
    index = (DOCS / "README.md").read_text()
    missing = [p.name for p in DOCS.glob("*.md") if p.name != "README.md" and f"]({p.name})" not in index]
    assert not missing, f"docs/README.md does not link {missing}"


def test_world_page_names_every_world_key_and_reward_constant():
    page = (DOCS / "world.md").read_text()
    keys = [f.name for f in dataclasses.fields(WorldConfig) if f.name != "source" and f"`{f.name}`" not in page]
    assert not keys, f"docs/world.md does not document the world keys {keys}"
    constants = [k for k, v in vars(rewards).items() if k.isupper() and isinstance(v, float) and f"`{k}`" not in page]
    assert not constants, f"docs/world.md does not name the reward constants {constants}"
    flat = " ".join(page.replace(">", " ").split())  # the citation, across its line breaks
    assert "AC-MASAC: An Attentive Curriculum Learning Framework for Heterogeneous UAV Swarm Coordination." in flat
    assert "Wanhao Liu, Junhong Dai, Yixuan Zhang, Shengyun Yin and Panshuo Li" in flat and "AAMAS 2026" in flat


def test_interface_pages_match_the_code():
    mav = (DOCS / "mavlink.md").read_text()
    for table in (PX4_MODES, ARDUCOPTER_MODES):
        for mode, number in table.items():
            assert re.search(rf"\b{mode}\b[^\n]*\b{number}\b", mav), f"docs/mavlink.md: mode {mode} = {number}"
    for mask in (MASK_VELOCITY_YAW_RATE, MASK_ACCEL_YAW_RATE):
        assert f"| {mask} (0x{mask:04X})" in mav
    bus = (DOCS / "bus.md").read_text()
    assert f"{payload.HEADER.size}-byte header" in bus, "docs/bus.md must describe the observation header payload.py writes"
    fields = re.findall(r"\d*[a-zA-Z]", payload.HEADER.format)  # "<2sBBHHIIB" -> 2s, B, B, H, ...
    for i, code in enumerate(fields):
        offset, size = struct.calcsize("<" + "".join(fields[:i])), struct.calcsize("<" + code)
        assert re.search(rf"^\| {offset} \| {size} \|", bus, re.M), f"docs/bus.md: no row for offset {offset} size {size}"
    for name in ("FLAG_POLICY", "FLAG_HOLDING", "FLAG_SENSOR_STALE", "FLAG_NO_MISSION"):
        assert re.search(rf"\| {getattr(payload, name)} \| `{name}` \|", bus), f"docs/bus.md: {name}"
    folder = (DOCS / "policy_folder.md").read_text()
    assert f'"{FORMAT}"' in folder and f"| `version` | integer | `{VERSION}` |" in folder
    schema = json.loads((ROOT / "sim" / "manifest.schema.json").read_text())
    undocumented = [k for k in schema["properties"] if f"| `{k}" not in folder]
    assert not undocumented, f"docs/policy_folder.md does not describe the manifest fields {undocumented}"
    for name in (*LEADER_INPUTS, *FOLLOWER_INPUTS, "action"):
        assert f"`{name}`" in folder, f"docs/policy_folder.md does not describe the graph input {name}"


def test_bus_page_schemas_parse_and_match_the_payloads():
    schemas = [json.loads(block) for block in re.findall(r"```json\n(.*?)```", (DOCS / "bus.md").read_text(), re.S)]
    mission = next(s for s in schemas if "mission" in s["title"])
    status = next(s for s in schemas if "status" in s["title"])
    assert mission["properties"]["v"]["const"] == payload.MISSION_VERSION
    assert mission["properties"]["state"]["enum"] == list(payload.MISSION_STATES)
    assert status["properties"]["v"]["const"] == payload.STATUS_VERSION
    assert set(status["properties"]["state"]["enum"]) == {s.value for s in State}, "docs/bus.md: the agent's states"


def test_license_is_the_apache_text_pyproject_declares():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert meta["license"] == {"text": "Apache-2.0"}
    text = (ROOT / "LICENSE").read_text()
    for phrase in ("Apache License", "Version 2.0, January 2004", "TERMS AND CONDITIONS FOR USE, REPRODUCTION, AND DISTRIBUTION",
                   "END OF TERMS AND CONDITIONS"):
        assert phrase in text


def _imports(package: str) -> dict[str, set[str]]:
    """{module file: every module it imports, at the top or inside a function} for the .py files of a package."""
    import ast

    out: dict[str, set[str]] = {}
    for path in (ROOT / package).rglob("*.py"):
        names: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module)
        out[str(path.relative_to(ROOT))] = names
    return out


def test_imports_point_the_way_the_architecture_page_says():
    """docs/architecture.md: sim imports neither policies nor swarm_bridge nor torch; swarm_bridge never policies or
    torch, and its onboard modules never the SITL harness; of swarm_bridge, policies imports only the filter."""
    def top(name: str) -> str:
        return name.split(".")[0]

    wrong = []
    for f, names in _imports("sim").items():
        wrong += [(f, n) for n in names if top(n) in ("policies", "swarm_bridge", "torch")]
    for f, names in _imports("swarm_bridge").items():
        wrong += [(f, n) for n in names if top(n) in ("policies", "torch")]
        if "/sitl/" not in f:
            wrong += [(f, n) for n in names if n.startswith("swarm_bridge.sitl")]
    for f, names in _imports("policies").items():
        wrong += [(f, n) for n in names if top(n) == "swarm_bridge" and n != "swarm_bridge.safety"]
    assert not wrong, wrong

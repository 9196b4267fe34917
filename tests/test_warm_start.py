"""scripts/warm_start.py: an exported policy's actors read back into a learner (checked against the
graphs by the script itself), a checkpoint that freezes the actors while the fresh critics warm up, and a
`swarm-train --resume` of it that trains."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import torch

from policies.checkpoint import load
from policies.export import learner_from_checkpoint
from script_util import load_script

ROOT = Path(__file__).resolve().parents[1]
POLICY = ROOT / "tests" / "data" / "policy_smoke"


def _script():
    return load_script("scripts/warm_start.py")


def test_warm_start_copies_the_actors_and_resumes(tmp_path):
    torch.set_num_threads(1)
    cfg = (ROOT / "configs" / "train" / "acmasac_finetune.toml").read_text()
    for old, new in (("num_envs = 16", "num_envs = 4"), ("batch_size = 256", "batch_size = 32"),
                     ("critic_warmup_updates = 3000", "critic_warmup_updates = 5"),
                     ("warmup_transitions = 512", "warmup_transitions = 64")):
        assert old in cfg
        cfg = cfg.replace(old, new)
    (tmp_path / "ft.toml").write_text(cfg)
    run = tmp_path / "run"
    assert _script().main(["--policy", str(POLICY), "--config", str(tmp_path / "ft.toml"), "--out", str(run)]) == 0
    state = load(run / "checkpoint.pt")
    assert state["counters"]["actor_frozen_until"] == 5 and state["counters"]["updates"] == 0
    # the saved checkpoint's actors act as the exported graphs do
    learner, _ = learner_from_checkpoint(run / "checkpoint.pt")
    assert _script().check_against_graphs(learner, POLICY, learner.cfg.profile) < 1e-4
    # a second warm start into the same folder is refused rather than overwriting the run
    assert _script().main(["--policy", str(POLICY), "--config", str(tmp_path / "ft.toml"), "--out", str(run)]) == 2
    r = subprocess.run([sys.executable, "-m", "policies.train", "--out", str(run), "--resume", "--max-updates", "12"],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert load(run / "checkpoint.pt")["counters"]["updates"] >= 12

"""scripts/collision_anatomy.py: its account of a policy's collisions agrees with the world's outcomes, and bad
input is refused in one line."""

from __future__ import annotations

import json
import subprocess
import sys

from policies.evaluate import evaluate, load_policy
from script_util import ROOT, load_script

COLLIDING = ROOT / "policies" / "pretrained" / "acmasac-paper-world"  # trained in the paper's world


def test_anatomy_counts_the_collisions_swarm_eval_counts():
    # The paper-world policy stacks its followers: in the safe world most of its episodes end in a vehicle
    # collision, which is what the script must take apart.
    policy = load_policy(COLLIDING)
    out = load_script("scripts/collision_anatomy.py").anatomy(policy, "world5", 8, 1)
    summary, _ = evaluate(policy, "world5", 8, 1, progress=False)
    assert sum(out["outcomes"].values()) == 8
    assert out["outcomes"].get("vehicle_collision", 0) == summary["collisions_by_cause"]["vehicle_collision"]
    assert out["outcomes"].get("success", 0) == round(summary["sr"] * 8)
    assert out["vehicle_collisions"] >= 1
    assert out["vehicle_collisions"] == out["with_leader"] + out["between_followers"] == len(out["collisions"])
    for c in out["collisions"]:
        assert c["distance_m"] < 3.0  # the world's vehicle_collision_radius: the pair named is one that collided
        assert 0 <= c["pair"][0] < c["pair"][1] <= 5
    assert out["collision_steps"] == sorted(c["step"] for c in out["collisions"])
    # the formation account is swarm-eval's: the same FKR, and a gathering step only where formation was reached
    assert abs(out["fkr"] - summary["fkr"]) < 1e-3
    assert 0 <= out["gathered_episodes"] <= 8
    assert (out["gathered_at_step_median"] is None) == (out["gathered_episodes"] == 0)
    assert all(v is None or 0.0 <= v <= 1.0 for v in out["in_formation_share_at_step"].values())


def test_anatomy_prints_one_json_line_and_refuses_bad_input():
    run = subprocess.run([sys.executable, str(ROOT / "scripts" / "collision_anatomy.py"), str(COLLIDING), "--episodes", "2"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    doc = json.loads(run.stdout.strip().splitlines()[-1])
    assert doc["episodes"] == 2 and doc["safety"] is False
    bad = subprocess.run([sys.executable, str(ROOT / "scripts" / "collision_anatomy.py"), str(COLLIDING), "--episodes", "0"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2
    assert bad.stderr.strip().splitlines() == ["collision_anatomy: --episodes must be at least 1, got 0"]
    missing = subprocess.run([sys.executable, str(ROOT / "scripts" / "collision_anatomy.py"), str(ROOT / "no_such_policy")],
                             capture_output=True, text=True, timeout=120)
    assert missing.returncode == 2 and len(missing.stderr.strip().splitlines()) == 1
    assert "Traceback" not in missing.stderr

"""scripts/recipe_seeds.py: it refuses runs it cannot report, by name, and its spread is the t interval."""

from __future__ import annotations

import json
import math

import pytest
import torch

from tests.script_util import load_script

recipe = load_script("scripts/recipe_seeds.py")


def _fake_run(folder, rounds_done: int, rounds_planned: int):
    folder.mkdir()
    (folder / "resumes.jsonl").write_text(json.dumps({"argv": ["distill.py", "--seed", "7"], "commit": "abc",
                                                      "settings": {"rounds": rounds_planned}}) + "\n")
    (folder / "selection.json").write_text(json.dumps({"best": {"round": 4, "snapshot": "snaps/policy_r0004.pt", "sr": 0.9,
                                                                "fkr": 0.8, "vehicle_collision": 1,
                                                                "median_min_separation": 9.0}}))
    torch.save({"round": rounds_done, "wall_s": 600.0}, folder / "checkpoint.pt")


def test_unfinished_and_missing_runs_are_refused_by_name(tmp_path):
    _fake_run(tmp_path / "half", 2, 4)
    with pytest.raises(recipe.RecipeError, match=r"half: 2 of 4 rounds done"):
        recipe.run_facts(tmp_path / "half")
    (tmp_path / "empty").mkdir()
    with pytest.raises(recipe.RecipeError, match=r"empty: no selection.json"):
        recipe.run_facts(tmp_path / "empty")
    assert recipe.main([str(tmp_path / "half"), "--out", str(tmp_path / "out")]) == 2
    assert not (tmp_path / "out").exists()  # nothing written for a refused set


def test_finished_run_facts(tmp_path):
    _fake_run(tmp_path / "done", 4, 4)
    f = recipe.run_facts(tmp_path / "done")
    assert (f["seed"], f["rounds"], f["wall_min"], f["resumes"]) == (7, 4, 10.0, 0)
    assert f["selected"]["round"] == 4 and f["snapshot"].endswith("done/snaps/policy_r0004.pt")


def test_spread_is_the_student_t_interval():
    s = recipe.spread([0.90, 0.95, 1.00])
    assert s["mean"] == pytest.approx(0.95) and s["std"] == pytest.approx(0.05)
    half = 4.303 * 0.05 / math.sqrt(3)  # t(0.975, 2 degrees of freedom)
    assert s["ci95"] == pytest.approx([0.95 - half, 0.95 + half])
    one = recipe.spread([0.9])
    assert one["std"] is None and one["ci95"] is None and one["n"] == 1

"""The compared methods: `run.algorithm` is live (each learned method trains its own networks, the
single-world ones never change stage, MADDPG's actor is deterministic), resume stays exact for
every learner, the configs share one budget, keys a method does not read are refused, the classic
controllers fly within the limits, and the comparison command writes its files and judges the
claims from the numbers."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from policies import compare, train
from policies.checkpoint import load
from policies.classic import RRTStarPursuit, assign_slots, classic_policy, formation_slots
from policies.compare_claims import judge_claims
from policies.evaluate import evaluate, main as eval_main
from policies.export import export_policy
from policies.methods import COMPARISON_CONFIGS, LEARNED, build_learner, learner_from_state
from policies.mlp_learners import MADDPG, MASAC, MLPFollowerActor, MLPLeaderActor
from policies.networks import AttentionBlock, TwinAttention
from policies.pooling import MeanPoolBlock, TwinMeanPool
from policies.rrtstar import path_clear, plan
from policies.train_config import build_train_config, load_train_config
from sim.contract import COLLISION_RADIUS, FOLLOWER_LIMITS, LEADER_LIMITS
from sim.env import BatchedSwarmEnv
from sim.worlds import ConfigError

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs" / "train"
COMPARISON = COMPARISON_CONFIGS
UPDATES = {"acmasac": 12, "cmasac": 12, "amasac": 12, "masac": 12, "maddpg": 12}


def smoke(config: str, out: Path, updates: int = 12, seed: int = 1, extra: tuple[str, ...] = (), resume: bool = False) -> dict:
    argv = ["--out", str(out), "--smoke", "--max-updates", str(updates)] + (
        ["--resume"] if resume else ["--config", str(CONFIGS / f"{config}.toml"), "--seed", str(seed)]) + list(extra)
    assert train.main(argv) == 0
    return load(out / train.CHECKPOINT)


def episodes(out: Path) -> list[dict]:
    with open(out / "episodes.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def full_learner(state: dict):
    """The whole learner of a checkpoint (critics included), as the trainer rebuilds it."""
    cfg = build_train_config({k: v for k, v in state["config"].items() if k != "source"})
    learner = build_learner(cfg.run.algorithm, cfg.sac, cfg.mlp, 5)
    if state["curriculum"]["stage"] > 1:
        learner.transfer()
    learner.load_full_state(state["learner"])
    return learner


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """RUNS/<method>/seed<S>/ of every learned method in the comparison layout (masac with two seeds);
    C-MASAC with one-episode stages so that it changes stage within the smoke budget."""
    base = tmp_path_factory.mktemp("runs")
    states = {}
    for m, cfg in COMPARISON.items():
        extra = ("--set", "curriculum.max_episodes_per_stage=[1,1,1,1,1]") if m == "cmasac" else ()
        states[m] = smoke(cfg, base / m / "seed1", UPDATES[m], extra=extra)
    states["masac_seed2"] = smoke("masac", base / "masac" / "seed2", seed=2)
    return base, states


# -- configs -----------------------------------------------------------------------------------
def test_comparison_configs_share_one_budget_and_differ_from_the_recipe_only_where_they_must():
    recipe = load_train_config(CONFIGS / "acmasac.toml").to_dict()
    cfgs = {m: load_train_config(CONFIGS / f"{c}.toml") for m, c in COMPARISON.items()}
    assert {m: c.run.algorithm for m, c in cfgs.items()} == {m: m for m in COMPARISON}
    budget = {(c.run.max_updates, c.run.num_envs, c.run.updates_per_step, c.run.warmup_transitions, c.sac.batch_size,
               c.run.replay_capacity, c.run.after_curriculum, c.run.threads) for c in cfgs.values()}
    assert len(budget) == 1 and next(iter(budget))[0] > 0 and next(iter(budget))[6] == "continue", budget
    for m in ("amasac", "masac", "maddpg"):
        assert cfgs[m].curriculum.worlds == (recipe["curriculum"]["worlds"][-1],)
    for m in ("acmasac", "cmasac"):
        doc = cfgs[m].to_dict()  # as loaded: the recipe states only what differs from the dataclass defaults
        changed = {(t, k) for t in ("run", "sac", "curriculum") for k in recipe[t] if recipe[t][k] != doc[t][k]}
        allowed = {("run", "max_updates"), ("run", "after_curriculum"), ("run", "max_minutes"), ("run", "snapshot_every_s")}
        assert changed - allowed == ({("run", "algorithm")} if m == "cmasac" else set()), changed
    shared = ("gamma", "tau", "lr_actor", "lr_critic", "reward_scale_leader", "reward_scale_follower")
    assert len({tuple(getattr(c.sac, k) for k in shared) for c in cfgs.values()}) == 1


@pytest.mark.parametrize("text, key", [
    ("[run]\nalgorithm = 'maddpg'\n[sac]\ntarget_entropy = -1.0\n[curriculum]\nworlds = ['world5']\nmax_episodes_per_stage = [9]\n",
     "sac.target_entropy"),
    ("[run]\nalgorithm = 'masac'\n[sac]\nbf16 = true\n[curriculum]\nworlds = ['world5']\nmax_episodes_per_stage = [9]\n", "sac.bf16"),
    ("[run]\nalgorithm = 'amasac'\n[curriculum]\nworlds = ['world4', 'world5']\nmax_episodes_per_stage = [9, 9]\n", "curriculum.worlds"),
    ("[run]\nalgorithm = 'amasac'\ncritic_transfer = 'keep'\n[curriculum]\nworlds = ['world5']\nmax_episodes_per_stage = [9]\n",
     "run.critic_transfer"),
    ("[run]\nalgorithm = 'acmasac'\n[mlp]\nhidden = [64]\n", "mlp.hidden"),
    ("[run]\nalgorithm = 'maddpg'\n[mlp]\nhidden = [0]\n[curriculum]\nworlds = ['world5']\nmax_episodes_per_stage = [9]\n", "mlp.hidden"),
    ("[run]\nalgorithm = 'masac'\n[mlp]\nexploration_noise = 0.2\n[curriculum]\nworlds = ['world5']\nmax_episodes_per_stage = [9]\n",
     "mlp.exploration_noise"),
    ("[run]\nafter_curriculum = 'continue'\n", "run.after_curriculum"),
    ("[run]\nafter_curriculum = 'later'\n", "run.after_curriculum"),
    ("[run]\nalgorithm = 'ppo'\n", "run.algorithm"),
])
def test_keys_a_method_does_not_read_are_refused_by_name(tmp_path, text, key):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_train_config(path)
    assert str(path) in str(exc.value) and key in str(exc.value)


def test_set_refuses_an_inert_key_too(tmp_path):
    with pytest.raises(ConfigError, match="sac.init_alpha"):
        train.main(["--config", str(CONFIGS / "maddpg.toml"), "--out", str(tmp_path / "x"), "--smoke", "--set", "sac.init_alpha=0.3"])


# -- run.algorithm is live ---------------------------------------------------------------------
def _module_types(module) -> set[type]:
    return {type(m) for m in module.modules()}


def test_each_method_trains_the_networks_it_names(runs):
    _, states = runs
    attention = {AttentionBlock, TwinAttention}
    for m in ("acmasac", "amasac"):
        types = _module_types(full_learner(states[m]))
        assert attention <= types and not {MeanPoolBlock, TwinMeanPool} & types
    types = _module_types(full_learner(states["cmasac"]))
    assert {MeanPoolBlock, TwinMeanPool} <= types and not attention & types
    assert "attn.v.weight" in states["cmasac"]["learner"]["leader"] and "attn.q.weight" not in states["cmasac"]["learner"]["leader"]
    for m, cls in (("masac", MASAC), ("maddpg", MADDPG)):
        learner = full_learner(states[m])
        assert isinstance(learner, cls) and not attention & _module_types(learner)
        assert isinstance(learner.leader, MLPLeaderActor) and isinstance(learner.follower, MLPFollowerActor)
    for m, state in states.items():
        method = m.split("_")[0]
        assert state["config"]["run"]["algorithm"] == method and state["counters"]["updates"] == UPDATES[method]


def test_curriculum_changes_stage_only_for_the_curriculum_methods(runs):
    base, states = runs
    for m in ("amasac", "masac", "maddpg"):
        rows = episodes(base / m / "seed1")
        assert rows and {r["stage"] for r in rows} == {"1"} and {r["world"] for r in rows} == {"world5"}
        assert states[m]["curriculum"]["stage"] == 1
    assert states["cmasac"]["curriculum"]["stage"] > 1 and (base / "cmasac" / "seed1" / "stage1.pt").is_file()


def test_maddpg_actor_is_deterministic_and_explores_with_gaussian_noise(runs):
    _, states = runs
    learner = full_learner(states["maddpg"])
    env = BatchedSwarmEnv("world5", 64, observation_profile="extended")
    zl, zf, fm = env.reset(seed=3)
    learner.train()  # no sampling anywhere in the actor, dropout or not
    t = [torch.as_tensor(x, dtype=torch.float32) for x in (zl, zf)]
    a1, a2 = learner.leader(t[0], t[1], torch.as_tensor(fm))[0], learner.leader(t[0], t[1], torch.as_tensor(fm))[0]
    assert torch.equal(a1, a2)
    det = learner.act(zl, zf, fm, deterministic=True)
    assert np.array_equal(det, learner.act(zl, zf, fm, deterministic=True))
    noisy = np.stack([learner.act(zl, zf, fm) for _ in range(20)])
    inside = np.abs(det) < 0.6  # away from the clip at +-1
    diff = (noisy - det)[:, inside]
    assert abs(diff.std() - learner.mlp_cfg.exploration_noise) < 0.02 and abs(diff.mean()) < 0.01
    masac = full_learner(states["masac"])  # MASAC's actor samples: two calls differ
    assert not np.array_equal(masac.act(zl, zf, fm), masac.act(zl, zf, fm))


@pytest.mark.parametrize("method", ["cmasac", "masac", "maddpg"])
def test_resume_is_exact_for_the_new_learners(tmp_path, method):
    extra = ("--set", "curriculum.max_episodes_per_stage=[1,1,1,1,1]") if method == "cmasac" else ()
    n = 6
    straight = smoke(COMPARISON[method], tmp_path / "a", n, extra=extra)
    smoke(COMPARISON[method], tmp_path / "b", 3, extra=extra)
    split = smoke(COMPARISON[method], tmp_path / "b", n, resume=True)
    if method == "cmasac":  # its first stage ends at update 2: the resume restores a transferred learner
        assert load(tmp_path / "b" / "checkpoint.pt")["curriculum"]["stage"] > 1
    a, b = straight["learner"], split["learner"]
    keys = [k for k in a if isinstance(a[k], dict) and k.startswith(("leader", "follower", "critic"))]
    assert keys and all(torch.equal(a[k][n], b[k][n]) for k in keys for n in a[k])
    assert torch.equal(straight["torch_rng"], split["torch_rng"]) and straight["np_rng"] == split["np_rng"]
    assert straight["counters"]["transitions"] == split["counters"]["transitions"]


def test_a_budget_run_passes_through_the_recipe_run(tmp_path):
    """after_curriculum = "continue" changes nothing before the curriculum completes: the budget
    run's last-stage checkpoint is the recipe run's final one; then it trains on to the budget."""
    one = ("--set", 'curriculum.worlds=["world1"]', "--set", "curriculum.max_episodes_per_stage=[1]")
    recipe = smoke("acmasac", tmp_path / "recipe", 400, extra=one)
    assert recipe["counters"]["finished"] and recipe["counters"]["updates"] < 400
    n = recipe["counters"]["updates"] + 5
    cont = ("--set", 'run.after_curriculum="continue"', "--set", f"run.max_updates={n}")
    budget = smoke("acmasac", tmp_path / "budget", n, extra=one + cont)
    assert budget["counters"]["curriculum_complete"] and not budget["counters"]["finished"] and budget["counters"]["updates"] == n
    at_end = load(tmp_path / "budget" / "stage1.pt")
    assert at_end["counters"]["updates"] == recipe["counters"]["updates"]
    for part in ("leader", "follower", "critic"):
        assert all(torch.equal(v, at_end["learner"][part][k]) for k, v in recipe["learner"][part].items())


def test_seed_flag_sets_the_run_seed_and_a_resume_keeps_it(tmp_path, capsys):
    state = smoke("masac", tmp_path / "r", 3, seed=7)
    assert state["config"]["run"]["seed"] == 7 and json.loads((tmp_path / "r" / "config.json").read_text())["run"]["seed"] == 7
    assert train.main(["--out", str(tmp_path / "r"), "--resume", "--seed", "8", "--smoke"]) == 2
    assert "seed 7" in capsys.readouterr().err


def test_every_learned_method_exports_with_a_truthful_manifest(runs, tmp_path):
    base, states = runs
    for m in ("cmasac", "maddpg"):  # mean pooling, and the MLP actors (masac's differ only in the head's width)
        out = export_policy(base / m / "seed1" / "checkpoint.pt", tmp_path / m)
        manifest = json.loads((out / "manifest.json").read_text())
        assert manifest["algorithm"] == m and max(manifest["parity_max_abs_error"].values()) < 1e-4
    assert set(LEARNED) == set(COMPARISON)
    assert isinstance(learner_from_state(states["maddpg"]).leader, MLPLeaderActor)


# -- classic controllers -----------------------------------------------------------------------
class LimitProbe:
    """Wraps a policy and records the largest |u| and |omega| it asked of each role."""

    def __init__(self, policy):
        self.policy, self.profile, self.worst = policy, policy.profile, np.zeros((2, 2))

    def bind(self, env):
        self.policy.bind(env)

    def act_batch(self, *args, **kwargs):
        a = self.policy.act_batch(*args, **kwargs)
        self.worst[0] = np.maximum(self.worst[0], np.abs(a[:, 0]).max(0))
        self.worst[1] = np.maximum(self.worst[1], np.abs(a[:, 1:]).reshape(-1, 2).max(0))
        return a


@pytest.mark.parametrize("name", ["rrtstar", "apf"])
def test_classic_controllers_fly_world1_within_the_limits(name):
    probe = LimitProbe(classic_policy(name))
    summary, _ = evaluate(probe, "world1", 8, 0, progress=False, record_slots=0)
    assert summary["sr"] >= 0.5, summary["collisions_by_cause"]
    assert probe.worst[0][0] <= LEADER_LIMITS.u_max + 1e-9 and probe.worst[0][1] <= LEADER_LIMITS.omega_max + 1e-9
    assert probe.worst[1][0] <= FOLLOWER_LIMITS.u_max + 1e-9 and probe.worst[1][1] <= FOLLOWER_LIMITS.omega_max + 1e-9
    assert probe.worst.min() > 0  # it did steer


def test_classic_controllers_take_lost_updates_and_the_per_vehicle_calls():
    for mode in ("mask", "hold"):  # hold goes through leader_action / follower_action one follower at a time
        summary, _ = evaluate(classic_policy("apf"), "world3", 4, 0, p_drop=0.3, drop_mode=mode, progress=False, record_slots=0)
        assert summary["episodes"] == 4
    with pytest.raises(RuntimeError, match="bind"):
        classic_policy("apf").leader_action(np.zeros((1, 9)), np.zeros((1, 5, 9)), np.zeros((1, 5), bool))


def test_swarm_eval_scores_a_classic_controller_by_name(tmp_path):
    assert eval_main(["--policy", "rrtstar", "--world", "world2", "--episodes", "3", "--json", str(tmp_path / "e.json")]) == 0
    assert json.loads((tmp_path / "e.json").read_text())["episodes"] == 3


def test_rrtstar_plans_around_inflated_obstacles():
    rng = np.random.default_rng(0)
    centres = np.array([[300.0, 300.0], [380.0, 260.0], [350.0, 380.0]])
    radii = np.full(3, COLLISION_RADIUS + 35.0)
    path, reached = plan(np.array([150.0, 150.0]), np.array([550.0, 450.0]), centres, radii, (45, 655, 45, 555), rng)
    assert reached and np.allclose(path[0], [150, 150]) and np.allclose(path[-1], [550, 450])
    assert len(path) > 2 and path_clear(path, centres, radii)
    straight, ok = plan(np.array([100.0, 100.0]), np.array([200.0, 100.0]), centres, radii, (45, 655, 45, 555), rng)
    assert ok and len(straight) == 2  # a clear straight segment is the plan
    walled = np.array([[550.0, 450.0]])  # the goal inside an obstacle: no connection, a branch towards it
    part, ok = plan(np.array([150.0, 150.0]), np.array([550.0, 450.0]), walled, np.array([60.0]), (45, 655, 45, 555), rng,)
    assert not ok and path_clear(part, walled, np.array([60.0]))


def test_followers_get_the_slots_closest_to_where_they_spawned():
    env = BatchedSwarmEnv("world5", 6)
    env.reset(seed=5)
    slot_of = assign_slots(env.leader, env.followers, env.follower_mask)
    assert all(sorted(row) == list(range(5)) for row in slot_of.tolist())
    slots = formation_slots(5)
    for e in range(6):
        c, s = np.cos(env.leader[e, 3]), np.sin(env.leader[e, 3])
        world = env.leader[e, :2] + np.stack([c * slots[:, 0] - s * slots[:, 1], s * slots[:, 0] + c * slots[:, 1]], -1)
        cost = lambda perm: np.hypot(*(env.followers[e, :, :2] - world[list(perm)]).T).sum()  # noqa: E731
        assert cost(slot_of[e]) <= cost(range(5)) + 1e-9
    assert np.all(np.hypot(*slots.T) < 50.0)  # every slot counts as in formation


def test_rrtstar_replans_only_when_needed():
    pol = RRTStarPursuit()
    evaluate(pol, "world1", 4, 0, progress=False, record_slots=0)
    assert pol.plans == 4  # no obstacles: one straight plan per episode


# -- the comparison ----------------------------------------------------------------------------
def test_compare_writes_json_figures_table_and_claims(runs, tmp_path):
    base, _ = runs
    out = tmp_path / "cmp"
    methods = list(COMPARISON) + ["rrtstar", "apf"]
    assert compare.main(["--methods", ",".join(methods), "--worlds", "world1,world5", "--episodes", "2", "--runs", str(base),
                         "--out", str(out)]) == 0
    doc = json.loads((out / "compare.json").read_text())
    assert set(doc["results"]) == set(methods)
    assert set(doc["results"]["masac"]["world5"]) == {"1", "2"} and set(doc["results"]["apf"]["world1"]) == {"-"}
    for key in ("sr", "sr_ci", "fkr", "fkr_ci", "smt", "smt_ci", "collisions_by_cause", "min_separation"):
        assert key in doc["results"]["maddpg"]["world1"]["1"]
    agg = doc["aggregate"]["masac"]["world1"]["sr"]
    assert agg["n"] == 2 and agg["ci95"] is not None and doc["aggregate"]["apf"]["world1"]["sr"]["ci95"] is None
    assert doc["budgets"]["equal"] and all(r["complete"] for m in COMPARISON for r in doc["runs"][m].values())
    assert [c["id"] for c in doc["claims"]] == [1, 2, 3, 4] and all(c["held"] in (True, False, None) for c in doc["claims"])
    # the smoke AC-MASAC never left world1 while A-MASAC trained on world5: their training returns do not compare, so
    # the claim is judged on both final policies' team return in the world5 evaluation
    c3 = doc["claims"][2]
    assert c3["numbers"]["basis"] == "evaluation on world5" and "not all on one world" in c3["text"]
    assert (c3["held"] is None) == (c3["numbers"]["amasac_eval_return"] <= 0)  # no excess over a non-positive return
    assert c3["numbers"]["acmasac_eval_return"] == doc["results"]["acmasac"]["world5"]["1"]["return_total"]["mean"]
    for name in ("metrics.png", "training_reward.png", "trajectories_world5.png"):
        assert (out / name).stat().st_size > 10_000, name
    md = (out / "compare.md").read_text()
    assert "| MADDPG |" in md and "The paper's claims" in md and "(4) RRT*" in md
    assert "Fewer than three training seeds so far: " in md and "MASAC (2)" in md
    # one cached evaluation per method, seed and world
    assert len(list((out / "evals").glob("*.json"))) == (len(methods) + 1) * 2


def test_compare_reuses_an_evaluation_by_content_not_by_file_times(runs, tmp_path, capsys):
    """The evals/ cache is keyed by what a result depends on: the policy's bytes, the world file's, the scorer's
    code, episodes and seed. A new file time (a fresh clone) reuses it; a changed world file is evaluated again."""
    import os
    import shutil

    base, _ = runs
    world = tmp_path / "wt.toml"
    shutil.copy(Path(__file__).resolve().parent.parent / "configs" / "worlds" / "world1.toml", world)
    args = ["--methods", "masac,apf", "--worlds", str(world), "--episodes", "1", "--runs", str(base),
            "--out", str(tmp_path / "cmp")]

    def evaluated() -> int:
        assert compare.main(args) == 0
        return capsys.readouterr().out.count("[compare] ")

    assert evaluated() == 3  # masac seeds 1 and 2, apf
    ckpt = base / "masac" / "seed1" / "checkpoint.pt"
    os.utime(ckpt, (ckpt.stat().st_atime, ckpt.stat().st_mtime + 3600))  # same bytes, another time
    os.utime(world, (world.stat().st_atime, world.stat().st_mtime + 3600))
    assert evaluated() == 0
    world.write_text(world.read_text() + "\n# an edit\n")
    assert evaluated() == 3


def test_compare_refuses_a_run_of_another_method_or_an_unfinished_one(runs, tmp_path, capsys):
    base, _ = runs
    (tmp_path / "masac").mkdir()
    (tmp_path / "masac" / "seed1").symlink_to(base / "maddpg" / "seed1")
    assert compare.main(["--methods", "masac", "--worlds", "world1", "--episodes", "1", "--runs", str(tmp_path), "--out",
                         str(tmp_path / "o")]) == 2
    assert "'maddpg', not 'masac'" in capsys.readouterr().err
    smoke("maddpg", tmp_path / "u" / "maddpg" / "seed1", 5, extra=("--max-minutes", "0"))  # stopped before its first update
    with pytest.raises(ValueError, match="not finished"):
        compare.discover(tmp_path / "u", "maddpg")
    assert compare.discover(tmp_path / "u", "maddpg", allow_incomplete=True)["1"]["complete"] is False


def test_a_run_config_is_named_as_the_repository_names_it():
    """A run records the absolute path of its config on the machine that trained it; the comparison reports it as
    configs/..., and leaves a config from elsewhere as it was given."""
    assert compare._config_name("/home/ci/clone/configs/train/acmasac_budget.toml") == "configs/train/acmasac_budget.toml"
    assert compare._config_name("/tmp/x/my_config.toml") == "/tmp/x/my_config.toml" and compare._config_name(None) is None


def test_a_sealed_run_is_discovered_as_its_checkpoint_was(runs, tmp_path):
    """scripts/seal_run.sh keeps the exported policy and episodes.csv of a finished run; the comparison reads the
    same budget, counters and algorithm from it as from the checkpoint, and scores its ONNX policy. A policy
    exported from anything but the final checkpoint is no sealed run."""
    import subprocess

    base, _ = runs
    dest = tmp_path / "kept" / "masac" / "seed1"
    r = subprocess.run(["bash", str(ROOT / "scripts" / "seal_run.sh"), str(base / "masac" / "seed1"), str(dest)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert not (dest / "checkpoint.pt").exists() and (dest / "episodes.csv").is_file()
    sealed, live = compare.discover(tmp_path / "kept", "masac")["1"], compare.discover(base, "masac")["1"]
    for key in ("algorithm", "updates", "transitions", "episodes", "max_updates", "complete", "run_seed", "curriculum_complete"):
        assert sealed[key] == live[key], key
    assert sealed["sealed"] and not live["sealed"] and sealed["kind"] == "onnx"
    assert compare.final_training_reward(dest) == compare.final_training_reward(base / "masac" / "seed1")
    manifest = json.loads((dest / "policy" / "manifest.json").read_text())
    manifest["training"]["checkpoint"] = "runs/x/snaps/policy_u0000012.pt"
    (dest / "policy" / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="not a run's final checkpoint.pt"):
        compare.discover(tmp_path / "kept", "masac")


def _doc(means: dict[str, dict[str, dict[str, float]]], worlds: list[str], runs: dict | None = None) -> dict:
    agg = {m: {w: {k: {"mean": v, "std": 0.0, "n": 3, "ci95": [v, v]} for k, v in means[m][w].items()} for w in worlds} for m in means}
    return {"aggregate": agg, "settings": {"worlds": worlds}, "runs": runs or {}}


def test_claims_follow_the_numbers():
    w = ["world1", "world2"]
    good = {"acmasac": {x: {"sr": 0.95, "fkr": 0.9, "smt": 250} for x in w}, "cmasac": {x: {"sr": 0.9, "fkr": 0.7, "smt": 240} for x in w},
            "rrtstar": {x: {"sr": 0.8, "fkr": 0.01, "smt": 100} for x in w}}
    runs = {"acmasac": {"1": {"training": {"final_return": 180.0, "worlds": ["world5_meanmatch"]}}},
            "amasac": {"1": {"training": {"final_return": 100.0, "worlds": ["world5_meanmatch"]}}}}
    c = judge_claims(_doc(good, w, runs))
    assert [x["held"] for x in c] == [True, True, True, True]
    assert abs(c[1]["numbers"]["mean_relative"] - (0.9 / 0.7 - 1)) < 1e-9 and abs(c[2]["numbers"]["excess"] - 0.8) < 1e-9
    bad = {k: {x: dict(v) for x, v in d.items()} for k, d in good.items()}
    bad["cmasac"]["world2"]["sr"] = 0.99  # C-MASAC wins a world
    bad["cmasac"]["world1"]["fkr"] = bad["cmasac"]["world2"]["fkr"] = 0.85  # only 6% below
    bad["rrtstar"]["world1"]["fkr"] = 0.2  # not near zero
    runs["amasac"]["1"]["training"]["final_return"] = 150.0  # AC-MASAC only 20% above
    c = judge_claims(_doc(bad, w, runs))
    assert [x["held"] for x in c] == [False, False, False, False]
    assert "world2 0.95 < 0.99 (C-MASAC)" in c[0]["text"]
    assert judge_claims(_doc({"acmasac": good["acmasac"]}, w))[1]["held"] is None  # no C-MASAC: not judged
    assert "(on 3 training seeds of AC-MASAC and 3 of C-MASAC)" in c[1]["text"]  # what a judgement rests on is said
    # final training episodes on different worlds: the excess is judged on the last world's evaluation team return
    runs["acmasac"]["1"]["training"]["worlds"] = ["world4"]
    other = _doc(good, w, runs)
    other["results"] = {"acmasac": {"world2": {"1": {"return_total": {"mean": 150.0}}}},
                        "amasac": {"world2": {"1": {"return_total": {"mean": 100.0}}, "2": {"return_total": {"mean": 50.0}}}}}
    c3 = judge_claims(other)[2]
    assert c3["held"] is True and c3["numbers"]["basis"] == "evaluation on world2" and abs(c3["numbers"]["excess"] - 1.0) < 1e-9
    other["results"]["acmasac"]["world2"]["1"]["return_total"]["mean"] = 80.0  # only 7% above the A-MASAC mean of 75
    assert judge_claims(other)[2]["held"] is False
    other["results"]["amasac"]["world2"]["1"]["return_total"]["mean"] = -300.0  # A-MASAC's mean now -125: "% above" undefined
    c3 = judge_claims(other)[2]
    assert c3["held"] is None and "not positive" in c3["text"] and c3["numbers"]["excess"] is None
    del other["results"]
    assert judge_claims(other)[2]["held"] is None  # no evaluation returns: not judged
    runs["acmasac"]["1"]["training"]["worlds"] = ["world4", "world5_meanmatch"]  # its last episodes spanned a stage change
    c3 = judge_claims(_doc(good, w, runs))[2]
    assert c3["numbers"].get("basis") != "training" and "not all on one world" in c3["text"]
    one = _doc(good, w, runs)
    for m in ("acmasac", "cmasac"):
        for x in w:
            for k in one["aggregate"][m][x].values():
                k["n"] = 1
    assert "(on 1 training seed of AC-MASAC)" in judge_claims(one)[0]["text"]

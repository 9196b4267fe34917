"""Training CLI: a smoke run logs and checkpoints, `--resume` continues to exactly the state a
straight run reaches, checkpoints are atomic, and config errors name the file and the key."""

import csv
import io
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from policies import train
from policies.checkpoint import load, save_atomic
from policies.train_config import build_train_config, load_train_config, refuse_idle_keys
from sim.worlds import ConfigError

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
CONFIG = str(ROOT / "configs" / "train" / "acmasac.toml")


def smoke(out, updates, resume=False):
    argv = ["--config", CONFIG, "--out", str(out), "--smoke", "--max-updates", str(updates)] + (["--resume"] if resume else [])
    assert train.main(argv) == 0
    return load(out / train.CHECKPOINT)


def learner_tensors(state):
    """Every learner tensor in a checkpoint: weights, targets, temperatures and optimiser moments."""
    s = state["learner"]
    out = {"log_alpha": s["log_alpha"]}
    for part in ("leader", "follower", "critic", "critic_target"):
        out.update({f"{part}.{k}": v for k, v in s[part].items()})
    for opt in ("opt_actor", "opt_critic", "opt_alpha"):
        for pid, st in s[opt]["state"].items():
            out.update({f"{opt}.{pid}.{k}": v for k, v in st.items() if torch.is_tensor(v)})
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("runs")
    straight = smoke(base / "straight", 60)
    split_30 = smoke(base / "split", 30)
    split_60 = smoke(base / "split", 60, resume=True)
    return base, straight, split_30, split_60


def test_smoke_run_writes_logs_config_and_checkpoint(runs):
    base, _, split_30, _ = runs
    out = base / "straight"
    for name in ("episodes.csv", "updates.csv", "config.json", train.CHECKPOINT):
        assert (out / name).exists(), name
    with open(out / "episodes.csv") as fh:
        header = next(csv.reader(fh))
    assert tuple(header) == train.EPISODE_FIELDS
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["run"]["seed"] == 1 and cfg["sac"]["batch_size"] == 32 and "commit" in cfg
    assert split_30["counters"]["updates"] == 30 and split_30["config"]["run"]["max_updates"] == 30
    assert not list(out.glob("*.tmp"))


def test_resume_continues_the_counters(runs):
    _, straight, split_30, split_60 = runs
    assert split_60["counters"]["updates"] == 60 == straight["counters"]["updates"]
    assert split_60["counters"]["transitions"] > split_30["counters"]["transitions"]
    assert split_60["counters"]["transitions"] == straight["counters"]["transitions"]
    assert split_60["counters"]["episodes"] == straight["counters"]["episodes"]


def test_resume_is_exact(runs):
    _, straight, split_30, split_60 = runs
    a, b, mid = learner_tensors(straight), learner_tensors(split_60), learner_tensors(split_30)
    assert a.keys() == b.keys()
    different = [k for k in a if not torch.equal(a[k], b[k])]
    assert not different, different[:10]
    assert any(not torch.equal(a[k], mid[k]) for k in a)  # the second half did train
    # the rest of the state the run continues from is the same too
    assert torch.equal(straight["torch_rng"], split_60["torch_rng"])
    assert straight["np_rng"] == split_60["np_rng"]
    assert straight["curriculum"] == split_60["curriculum"]
    for k, v in straight["env"].items():
        if k != "_acc":
            assert (v == split_60["env"][k]).all(), k
    for sa, sb in zip(straight["replay"]["buffers"], split_60["replay"]["buffers"]):
        assert sa["size"] == sb["size"] and sa["pos"] == sb["pos"]
        assert all(torch.equal(sa["data"][k], sb["data"][k]) for k in sa["data"])


def test_resume_is_exact_across_stage_changes(tmp_path):
    """Stages capped at one episode: the split point falls after a stage change (critics re-made)."""
    cfg = CONFIG  # the recipe, its stages capped at one episode below

    def run(out, updates, resume=False):
        argv = ["--config", str(cfg), "--out", str(out), "--smoke", "--max-updates", str(updates), "--set", 'run.critic_transfer="reinit"',
                "--set", "curriculum.max_episodes_per_stage=[1,1,1,1,1]"]
        assert train.main(argv + (["--resume"] if resume else [])) == 0
        return load(out / train.CHECKPOINT)

    straight = run(tmp_path / "a", 50)
    mid = run(tmp_path / "b", 25)
    split = run(tmp_path / "b", 50, resume=True)
    assert mid["curriculum"]["stage"] > 1, "the split point should come after a stage change"
    assert (tmp_path / "b" / "stage1.pt").exists()
    assert straight["curriculum"] == split["curriculum"]
    a, b = learner_tensors(straight), learner_tensors(split)
    assert a.keys() == b.keys() and not [k for k in a if not torch.equal(a[k], b[k])]


def test_new_run_refuses_an_existing_checkpoint(runs, capsys):
    base = runs[0]
    assert train.main(["--config", CONFIG, "--out", str(base / "straight"), "--smoke"]) == 2
    assert "--resume" in capsys.readouterr().err


# -- atomic checkpoints ---------------------------------------------------------------------
def test_save_atomic_leaves_only_the_complete_file(tmp_path):
    path = tmp_path / "ck.pt"
    save_atomic({"w": torch.arange(5)}, path)
    assert torch.equal(load(path)["w"], torch.arange(5))
    save_atomic({"w": torch.arange(7)}, path)
    assert torch.equal(load(path)["w"], torch.arange(7))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck.pt"]


def test_failed_save_keeps_the_old_file_and_no_temp(tmp_path):
    path = tmp_path / "ck.pt"
    save_atomic({"w": torch.ones(3)}, path)
    before = path.read_bytes()
    with pytest.raises(Exception):
        save_atomic({"w": torch.zeros(3), "bad": lambda: None}, path)  # a lambda cannot be pickled
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck.pt"]


def test_load_missing_checkpoint_names_it(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        load(tmp_path / "nope.pt")


# -- config validation ----------------------------------------------------------------------
def write(tmp_path, text):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("text, key", [
    ("[run]\nnum_envs = 0\n", "run.num_envs"),
    ("[run]\nnum_envs = 2.5\n", "run.num_envs"),
    ("[run]\nprofile = 'fancy'\n", "run.profile"),
    ("[sac]\ngamma = 1.5\n", "sac.gamma"),
    ("[sac]\nbf16 = 1\n", "sac.bf16"),
    ("[sac]\nlr_actor = 'fast'\n", "sac.lr_actor"),
    ("[curriculum]\nworlds = ['world1', 'world99']\nmax_episodes_per_stage = [1, 2]\n", "world99"),
    ("[curriculum]\nmax_episodes_per_stage = [1, 2]\n", "curriculum.max_episodes_per_stage"),
    ("[run]\nnum_envz = 4\n", "num_envz"),
    ("[runn]\nseed = 1\n", "runn"),
    ("[run]\ncritic_transfer = 'sometimes'\n", "run.critic_transfer"),
])
def test_config_errors_name_the_file_and_the_key(tmp_path, text, key):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as exc:
        load_train_config(path)
    assert str(path) in str(exc.value) and key in str(exc.value)


def test_config_invalid_toml_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_train_config(write(tmp_path, "[run\n"))
    with pytest.raises(ConfigError, match="missing.toml"):
        load_train_config(tmp_path / "missing.toml")


def test_shipped_configs_load_and_profile_reaches_the_learner():
    for name in ("acmasac.toml", "acmasac_paper.toml"):
        cfg = load_train_config(ROOT / "configs" / "train" / name)
        assert cfg.sac.profile == cfg.run.profile
    cfg = build_train_config({"run": {"profile": "paper"}})
    assert cfg.sac.profile == "paper" and cfg.source == "<dict>"


def test_set_overrides_apply_on_resume_and_are_validated(tmp_path):
    out = tmp_path / "r"
    assert train.main(["--smoke", "--out", str(out), "--max-updates", "5"]) == 0
    assert train.main(["--smoke", "--out", str(out), "--resume", "--max-updates", "8",
                       "--set", "curriculum.max_episodes_per_stage=[7,6,5,4,3]"]) == 0
    state = load(out / "checkpoint.pt")
    assert tuple(state["config"]["curriculum"]["max_episodes_per_stage"]) == (7, 6, 5, 4, 3)
    assert state["counters"]["updates"] == 8
    assert json.loads((out / "resumes.jsonl").read_text().splitlines()[-1])["set"] == ["curriculum.max_episodes_per_stage=[7,6,5,4,3]"]
    with pytest.raises(ConfigError, match="curriculum.sr_threshold"):
        train.main(["--smoke", "--out", str(out), "--resume", "--set", "curriculum.sr_threshold=7"])
    with pytest.raises(SystemExit, match="TABLE.KEY=VALUE"):
        train.main(["--smoke", "--out", str(out), "--resume", "--set", "nonsense"])


def test_resume_drops_log_rows_written_after_the_checkpoint(tmp_path):
    out = tmp_path / "r"
    assert train.main(["--smoke", "--out", str(out), "--max-updates", "5"]) == 0
    saved = load(out / "checkpoint.pt")["counters"]["episodes"]
    with open(out / "episodes.csv", "a", newline="") as fh:  # rows a crash left behind the checkpoint
        csv.writer(fh).writerow([saved + 1] + ["0"] * 10)
    assert train.main(["--smoke", "--out", str(out), "--resume", "--max-updates", "5"]) == 0
    with open(out / "episodes.csv", newline="") as fh:
        episodes = [int(r["episode"]) for r in csv.DictReader(fh)]
    assert episodes == sorted(set(episodes)) and all(e <= saved for e in episodes)


def test_sigterm_checkpoints_and_exits_cleanly(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "r"
    proc = subprocess.Popen([sys.executable, "-m", "policies.train", "--smoke", "--out", str(out), "--max-updates", "100000"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        end = time.monotonic() + 180  # a cold start (imports, replay warm-up, first updates) on a busy machine
        while not (out / "updates.csv").exists() or (out / "updates.csv").stat().st_size < 200:  # a few updates logged
            assert time.monotonic() < end and proc.poll() is None, "training did not start"
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        text, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, text
    assert "stop requested" in text
    assert load(out / "checkpoint.pt")["counters"]["updates"] > 0


@pytest.mark.parametrize("mode", ["reinit", "keep"])
def test_critic_transfer_reinit_or_keep_at_a_stage_change(tmp_path, mode):
    """At the stage change the critic is either re-made (the paper) or carried over (decision)."""
    out = tmp_path / mode
    assert train.main(["--config", CONFIG, "--out", str(out), "--smoke", "--max-updates", "25",
                       "--set", "curriculum.max_episodes_per_stage=[1,1,1,1,1]", "--set", f'run.critic_transfer="{mode}"']) == 0
    stage1 = load(out / "stage1.pt")["learner"]
    # the trainer's state right after the change: rebuild it from stage1.pt and advance by hand
    t = train.Trainer(build_train_config({k: v for k, v in load(out / train.CHECKPOINT)["config"].items() if k != "source"}),
                      tmp_path / "probe")
    t.restore(load(out / "stage1.pt"))
    t._change_stage()
    after = t.learner.critic.state_dict()
    same = all(torch.equal(after[k], stage1["critic"][k]) for k in after)
    assert same == (mode == "keep")
    assert all(torch.equal(t.learner.leader.state_dict()[k], v) for k, v in stage1["leader"].items())


def test_snapshots_are_small_and_load_for_evaluation_and_export(tmp_path):
    from policies.evaluate import evaluate, load_policy
    from policies.export import export_policy

    out = tmp_path / "r"
    assert train.main(["--smoke", "--out", str(out), "--max-updates", "30", "--set", "run.snapshot_every_s=0.01"]) == 0
    snaps = sorted((out / "snaps").glob("policy_u*.pt"))
    assert snaps, "no snapshot written"
    snap = load(snaps[-1])
    assert snap["snapshot"] and "replay" not in snap and "critic" not in snap["learner"]
    assert snaps[-1].stat().st_size < (out / train.CHECKPOINT).stat().st_size / 2
    summary, _ = evaluate(load_policy(snaps[-1]), "world1", 2, 0, progress=False, record_slots=0)
    assert summary["episodes"] == 2
    export_policy(snaps[-1], tmp_path / "exported")
    assert (tmp_path / "exported" / "leader.onnx").exists() and (tmp_path / "exported" / "manifest.json").exists()


def test_resume_applies_a_changed_learning_rate(tmp_path):
    """Adam stores its lr; a resume with --set sac.lr_actor=... must use the new one."""
    out = tmp_path / "r"
    assert train.main(["--smoke", "--out", str(out), "--max-updates", "5"]) == 0
    assert train.main(["--smoke", "--out", str(out), "--resume", "--max-updates", "8", "--set", "sac.lr_actor=3e-5"]) == 0
    state = load(out / train.CHECKPOINT)
    assert {g["lr"] for g in state["learner"]["opt_actor"]["param_groups"]} == {3e-5}
    assert {g["lr"] for g in state["learner"]["opt_critic"]["param_groups"]} == {state["config"]["sac"]["lr_critic"]}


def test_snapshot_scores_plot_and_missing_scores_error(tmp_path):
    from policies.curves import plot_snapshot_scores

    run = tmp_path / "r"
    run.mkdir()
    with pytest.raises(ValueError, match="snapshot_scores.jsonl"):
        plot_snapshot_scores([run], tmp_path / "x.png")
    rows = [{"snapshot": f"policy_u{u:07d}.pt", "updates": u, "world": "world5", "seed": 1, "episodes": 40, "sr": sr, "fkr": 0.8}
            for u, sr in ((300, 0.2), (100, 0.5), (200, 0.9))]
    (run / "snapshot_scores.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    png = plot_snapshot_scores([run], tmp_path / "s.png", mark=(str(run), 200))
    assert png.stat().st_size > 10_000
    from policies.curves import load_snapshot_scores
    assert [r["updates"] for r in load_snapshot_scores(run)] == [100, 200, 300]


def test_shielded_training_flies_and_stores_the_filtered_action(tmp_path):
    """A "flown" shield stage: what the world steps and what the replay stores is the action after the onboard
    separation filter, here on a world whose followers start stacked on the leader (the filter must act)."""
    from policies.train import Trainer
    from sim.contract import scale_action, unscale_action
    from swarm_bridge.safety import filter_swarm

    cfg = load_train_config(str(ROOT / "configs" / "train" / "acmasac_finetune_shield.toml"))
    assert cfg.curriculum.shield == ("flown",)
    cfg.run.num_envs = 4
    trainer = Trainer(cfg, tmp_path / "run")
    env = trainer.env
    env.followers[:, :, :2] = env.leader[:, None, :2] + np.array([4.0, 0.0])  # every follower 4 m from the leader
    env.followers[:, :, 2:] = env.leader[:, None, 2:]
    act = np.random.default_rng(0).uniform(-1, 1, (4, 1 + env.max_followers, 2)).astype(np.float32)
    expect = unscale_action(filter_swarm(env.leader, env.followers, env.follower_mask, scale_action(act, env.roles),
                                         env.obstacles, env.obstacle_mask).action, env.roles)
    got = trainer._shielded(act)
    assert got.dtype == act.dtype and np.allclose(got, expect, atol=1e-6)
    assert not np.allclose(got, act)  # it did act


def test_proposed_shield_replay_stores_the_policy_action_and_penalises_the_correction(tmp_path):
    """A "proposed" shield stage: the world flies the filtered action, the replay stores the policy's own, and its
    rewards are the world's less coef x |proposed - flown| per vehicle (so a correction the filter had to make costs
    the policy); vehicles the filter left alone pay nothing. Checked on the real replay after one real step, with the
    followers stacked 4 m from the leader so that the filter acts."""
    from policies.train import Trainer

    cfg = load_train_config(str(ROOT / "configs" / "train" / "acmasac_shield_penalty.toml"))
    assert set(cfg.curriculum.shield) == {"proposed"}
    cfg.run.num_envs, cfg.run.warmup_transitions = 4, 0
    trainer = Trainer(cfg, tmp_path / "run")
    env = trainer.env
    env.followers[:, :, :2] = env.leader[:, None, :2] + np.array([4.0, 0.0])
    env.followers[:, :, 2:] = env.leader[:, None, 2:]
    zl, zf, fm = trainer.obs
    flown, learnt = trainer._behaviour(zl, zf, fm)
    assert not np.allclose(flown, learnt)  # the filter acted and the replay keeps what the policy proposed
    assert np.array_equal(flown, trainer._shielded(learnt))
    pen_l, pen_f = trainer._shield_penalty(flown, learnt, fm)
    change = np.linalg.norm(learnt.astype(np.float64) - flown, axis=-1)
    assert np.allclose(pen_l, cfg.run.shield_penalty_leader * change[:, 0])
    assert np.allclose(pen_f, cfg.run.shield_penalty_follower * change[:, 1:] * fm)
    assert (pen_f[change[:, 1:] == 0] == 0).all() and pen_f.max() > 0
    # a "flown" stage: what is stored is what flew, and nothing is penalised
    cfg.curriculum.shield = ("flown",) * 5
    flown2, learnt2 = Trainer(cfg, tmp_path / "run2")._behaviour(zl, zf, fm)
    assert flown2 is learnt2
    assert not np.any(trainer._shield_penalty(flown2, learnt2, fm)[1])


def test_fading_shield_flies_the_filter_only_where_the_episode_drew_it_and_fades_to_none(tmp_path):
    """A "fading" shield stage: environments whose episode drew the shield fly and store the filtered action, the
    others the policy's own; the draw's probability falls from 1 at the stage's start to 0 after
    run.shield_fade_episodes episodes, only the episodes flown without it enter the stage's criteria window, and the
    draws survive a checkpoint. Followers stacked 4 m from the leader, so
    that the filter acts."""
    from policies.train import Trainer

    cfg = load_train_config(str(ROOT / "configs" / "train" / "acmasac_shield_fading.toml"))
    assert cfg.curriculum.shield[-2:] == ("fading", "off") and cfg.run.shield_fade_episodes > 0
    cfg = build_train_config({"run": {"num_envs": 4, "warmup_transitions": 0, "explore": False, "shield_fade_episodes": 10},
                              "curriculum": {"worlds": ["world5"], "shield": ["fading"], "max_episodes_per_stage": [99]}}, "t.toml")
    trainer = Trainer(cfg, tmp_path / "run")
    assert trainer.shield_on.all()  # a stage starts with every episode shielded
    env = trainer.env
    env.followers[:, :, :2] = env.leader[:, None, :2] + np.array([4.0, 0.0])
    env.followers[:, :, 2:] = env.leader[:, None, 2:]
    zl, zf, fm = trainer.obs
    trainer.shield_on[:] = [True, False, True, False]
    flown, learnt = trainer._behaviour(zl, zf, fm)
    own = trainer.learner.act(zl, zf, fm, deterministic=True)
    assert flown is learnt  # what flew is what is stored
    assert np.array_equal(flown[[1, 3]], own[[1, 3]])
    assert np.array_equal(flown[[0, 2]], trainer._shielded(own)[[0, 2]]) and not np.allclose(flown[[0, 2]], own[[0, 2]])

    def share_drawn(finished: int, n: int = 2000) -> float:
        trainer.curriculum.stage_episodes = finished
        hits = 0
        for _ in range(n):
            trainer._draw_shield(0)
            hits += bool(trainer.shield_on[0])
        return hits / n
    assert share_drawn(0) == 1.0 and share_drawn(10) == 0.0 and share_drawn(25) == 0.0
    assert abs(share_drawn(5) - 0.5) < 0.05 and abs(share_drawn(8) - 0.2) < 0.04
    # the stage's criteria judge the policy alone: shielded episodes count towards the cap, not into the window
    trainer.curriculum.stage_episodes = 0
    trainer.shield_on[:] = [True, True, False, True]
    done = {"done": np.ones(4, bool), "success": np.ones(4, bool), "fkr": np.ones(4), "return_total": np.full(4, 50.0),
            "return_leader": np.full(4, 50.0), "length": np.full(4, 300), "outcome": np.ones(4, int),
            "min_separation": np.array([12.0, 9.5, 3.25, np.inf])}
    trainer._ep_fh = io.StringIO()  # the episode log, opened by train() (not run here)
    trainer._ep_csv, trainer.tb = csv.writer(trainer._ep_fh), None
    trainer._episodes({"episode": done})
    assert trainer.curriculum.stage_episodes == 4 and trainer.curriculum.window_stats()["n"] == 1
    logged = list(csv.DictReader(io.StringIO(trainer._ep_fh.getvalue()), fieldnames=train.EPISODE_FIELDS))
    assert [r["shielded"] for r in logged] == ["1", "1", "0", "1"]  # each episode's own draw, before the next one
    assert [r["min_separation"] for r in logged] == ["12.0", "9.5", "3.25", ""]
    trainer.shield_on[:] = [False, True, True, False]
    again = Trainer(cfg, tmp_path / "run2")
    again.restore(trainer.state())
    assert again.shield_on.tolist() == [False, True, True, False]
    with pytest.raises(ConfigError, match="run.shield_fade_episodes.*no stage"):
        refuse_idle_keys(build_train_config({"run": {"shield_fade_episodes": 10}}, "t.toml"),
                         {"run": {"shield_fade_episodes": 10}}, "t.toml")


def test_the_stage_world_takes_the_curriculum_speed_match_and_scores_like_the_old_meanmatch_world(tmp_path):
    """curriculum.leader_speed_match is a reward option of training: stage k flies world k with the stage's entry in
    place of the world's own leader_speed_match; world5 with "mean" is the world the recipe used to name
    world5_meanmatch (every key equal), and a list of the wrong length is refused naming the key."""
    import dataclasses

    from policies.train import Trainer
    from policies.train_config import build_train_config
    from sim.worlds import load_world

    cfg = load_train_config(CONFIG)
    cfg.run.num_envs = 2
    trainer = Trainer(cfg, tmp_path / "run")
    assert (trainer.world.name, trainer.world.leader_speed_match) == ("world1", "sum")
    trainer.curriculum.stage = 5
    trainer._make_env()
    want = dataclasses.replace(load_world("world5_meanmatch", observation_profile=cfg.run.profile), name="world5")
    assert trainer.world == want and trainer.env.world.leader_speed_match == "mean"
    with pytest.raises(ConfigError, match="curriculum.leader_speed_match.*expected 5 entries"):
        build_train_config({"curriculum": {"leader_speed_match": ["mean"]}}, "t.toml")
    own = build_train_config({"curriculum": {"worlds": ["world5_meanmatch"], "max_episodes_per_stage": [9]}}, "t.toml")
    assert own.curriculum.leader_speed_match == ("world",)  # worlds set, the key not: each world's own
    t2 = Trainer(own, tmp_path / "run2")
    assert t2.world.leader_speed_match == "mean" and t2.world.name == "world5_meanmatch"
    with pytest.raises(ConfigError, match="curriculum.leader_speed_match"):
        build_train_config({"curriculum": {"leader_speed_match": ["sum", "sum", "sum", "mean", "median"]}}, "t.toml")


def test_shield_settings_no_stage_reads_are_refused():
    """A setting that would be accepted and then ignored is an error that names the key: the shield's d_safe with no
    shielded stage, its penalties with no "proposed" stage; an unknown mode or a schedule of the wrong length too."""
    from policies.train_config import build_train_config, refuse_idle_keys

    def written(doc):  # as load_train_config takes a file: built, then what was written checked
        refuse_idle_keys(build_train_config(doc, "t.toml"), doc, "t.toml")
        return build_train_config(doc, "t.toml")
    with pytest.raises(ConfigError, match="run.shield_d_safe.*no stage"):
        written({"run": {"shield_d_safe": 8.0}})
    with pytest.raises(ConfigError, match="run.shield_penalty_follower.*no stage"):
        written({"run": {"shield_penalty_follower": 50.0}, "curriculum": {"shield": ["flown"] * 5}})
    with pytest.raises(ConfigError, match="curriculum.shield"):
        build_train_config({"curriculum": {"shield": ["flown", "flown", "flown", "flown", "both"]}}, "t.toml")
    with pytest.raises(ConfigError, match="curriculum.shield.*expected 5 entries"):
        build_train_config({"curriculum": {"shield": ["flown"]}}, "t.toml")
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['shield'\] in \[run\]"):  # the old switch is gone
        build_train_config({"run": {"shield": True}}, "t.toml")
    ok = written({"run": {"shield_d_safe": 8.0, "shield_penalty_leader": 1.0},
                  "curriculum": {"shield": ["flown"] * 4 + ["proposed"]}})
    assert ok.run.shield_d_safe == 8.0 and ok.curriculum.shield[-1] == "proposed"


def test_the_shield_schedule_follows_the_stage_and_flies_its_d_safe(tmp_path):
    """curriculum.shield is read per stage: the staged recipe flies "flown" on stages 1-4, "proposed" on 5 and nothing
    on 6, and its training filter keeps run.shield_d_safe (8 m), not the flight filter's 5 m."""
    from policies.train import Trainer
    from sim.contract import scale_action, unscale_action
    from swarm_bridge.safety import SafetyParams, filter_swarm

    cfg = load_train_config(str(ROOT / "configs" / "train" / "acmasac_shield_staged.toml"))
    cfg.run.num_envs, cfg.run.warmup_transitions = 4, 0
    trainer = Trainer(cfg, tmp_path / "run")
    modes = []
    for stage in range(1, 7):
        trainer.curriculum.stage = stage
        modes.append(trainer.curriculum.shield)
    assert modes == ["flown"] * 4 + ["proposed", "off"]
    trainer.curriculum.stage = 1
    env = trainer.env
    env.followers[:, :, :2] = env.leader[:, None, :2] + np.array([7.0, 0.0])  # inside 8 m, outside 5 m
    env.followers[:, :, 2:] = env.leader[:, None, 2:]
    act = np.random.default_rng(1).uniform(-1, 1, (4, 1 + env.max_followers, 2)).astype(np.float32)
    got = trainer._shielded(act)

    def filtered(d_safe: float) -> np.ndarray:
        return unscale_action(filter_swarm(env.leader, env.followers, env.follower_mask, scale_action(act, env.roles),
                                           env.obstacles, env.obstacle_mask, SafetyParams(d_safe=d_safe)).action, env.roles)
    assert np.allclose(got, filtered(8.0), atol=1e-6) and not np.allclose(got, filtered(5.0), atol=1e-6)
    trainer.curriculum.stage = 6
    flown, learnt = trainer._behaviour(*trainer.obs)
    assert flown is learnt  # "off": the policy's action flies and is stored


def test_the_recipe_is_the_dataclass_defaults():
    """configs/train/acmasac.toml states only what differs from the dataclasses: its [run], [sac] and [curriculum] are
    the defaults, which hold the recipe's values (docs/world.md, Learner)."""
    import dataclasses
    import tomllib

    from policies.acmasac import SACConfig
    from policies.curriculum import CurriculumConfig
    from policies.train_config import RunConfig

    cfg = load_train_config(CONFIG)
    assert dataclasses.asdict(cfg.run) == dataclasses.asdict(RunConfig())
    assert dataclasses.asdict(cfg.curriculum) == dataclasses.asdict(CurriculumConfig())
    r, c = cfg.run, cfg.curriculum
    assert (r.num_envs, r.threads, r.critic_transfer, r.snapshot_every_s, r.max_minutes) == (16, 1, "keep", 60.0, 105.0)
    assert c.worlds == ("world1", "world2", "world3", "world4", "world5")
    assert c.leader_speed_match == ("sum", "sum", "sum", "mean", "mean")
    assert c.max_episodes_per_stage == (1500, 800, 800, 800, 100000)
    assert (cfg.sac.init_alpha, cfg.sac.reward_scale_leader, cfg.sac.reward_scale_follower, cfg.sac.bf16) == (0.05, 0.1, 0.01, False)
    doc = tomllib.loads(Path(CONFIG).read_text())
    restated = {t: [k for k, v in doc[t].items() if getattr(cfg_default, k) == v]
                for t, cfg_default in (("run", RunConfig()), ("sac", SACConfig()), ("curriculum", CurriculumConfig()))}
    assert restated == {"run": [], "sac": [], "curriculum": []}
    assert dataclasses.asdict(cfg.sac) == dataclasses.asdict(SACConfig(profile=cfg.run.profile))  # sac.profile follows run


def test_explore_false_flies_the_mean_action(tmp_path):
    """run.explore = false: past the warm-up the run flies the policy's deterministic (mean) action, the same on every
    call; with the default (true) two calls on the same observations differ (sampled)."""
    from policies.train import Trainer

    cfg = load_train_config(CONFIG)
    cfg.run.num_envs, cfg.run.warmup_transitions = 4, 0
    for explore in (False, True):
        cfg.run.explore = explore
        trainer = Trainer(cfg, tmp_path / f"run_{explore}")
        zl, zf, fm = trainer.obs
        (a1, s1), (a2, _) = trainer._behaviour(zl, zf, fm), trainer._behaviour(zl, zf, fm)
        assert a1 is s1  # no shield: what flies is what is stored
        if explore:
            assert not np.allclose(a1, a2)
        else:
            assert np.array_equal(a1, a2) and np.array_equal(a1, trainer.learner.act(zl, zf, fm, deterministic=True))


def test_the_shielded_recipe_is_the_recipe_with_the_shield():
    """configs/train/acmasac_shield.toml and acmasac_shield_penalty.toml differ from the recipe in curriculum.shield
    alone ("flown", resp. "proposed", on every stage)."""
    base = load_train_config(CONFIG).to_dict()
    shielded = load_train_config(str(ROOT / "configs" / "train" / "acmasac_shield.toml")).to_dict()
    diff = {(t, k) for t in ("run", "sac", "curriculum") for k in base[t] if base[t][k] != shielded[t][k]}
    assert diff == {("curriculum", "shield")} and shielded["curriculum"]["shield"] == ("flown",) * 5
    penalised = load_train_config(str(ROOT / "configs" / "train" / "acmasac_shield_penalty.toml")).to_dict()
    diff = {(t, k) for t in ("run", "sac", "curriculum") for k in base[t] if base[t][k] != penalised[t][k]}
    assert diff == {("curriculum", "shield")} and penalised["curriculum"]["shield"] == ("proposed",) * 5


def test_in_run_selection_scores_on_validation_seeds_keeps_the_best_and_leaves_training_as_it_was(tmp_path):
    """run.select_every_updates: in the last stage, every N updates the policy is scored on validation seeds and the
    best kept as best.pt with selection.json naming it. The scoring points are update counts, a resume continues
    them, and scoring disturbs nothing: the learner at the end is bit-equal to a run without selection."""
    from policies.selection import score_key

    one_stage = ["--set", 'curriculum.worlds=["world1"]', "--set", "curriculum.max_episodes_per_stage=[100000]"]
    select = ["--set", "run.select_every_updates=20", "--set", "run.select_episodes=3"]

    def run(out, updates, extra, resume=False):
        argv = ["--config", CONFIG, "--out", str(out), "--smoke", "--max-updates", str(updates)] + one_stage + extra
        assert train.main(argv + (["--resume"] if resume else [])) == 0
        return load(out / train.CHECKPOINT)

    plain = run(tmp_path / "plain", 60, [])
    run(tmp_path / "sel", 30, select)
    selected = run(tmp_path / "sel", 60, select, resume=True)
    a, b = learner_tensors(plain), learner_tensors(selected)
    assert not [k for k in a if not torch.equal(a[k], b[k])]  # selection left the training untouched
    assert torch.equal(plain["torch_rng"], selected["torch_rng"]) and plain["np_rng"] == selected["np_rng"]
    rows = [json.loads(line) for line in (tmp_path / "sel" / "snapshot_scores.jsonl").read_text().splitlines()]
    assert [r["updates"] for r in rows] == [20, 40, 60]  # the warm-up's first update is update 1; every 20 after
    assert all(r["seed"] == 1 and r["episodes"] == 3 and r["world"] == "world1" for r in rows)
    best = max(rows, key=score_key)
    chosen = json.loads((tmp_path / "sel" / "selection.json").read_text())
    assert chosen["best"] == best["snapshot"] and chosen["seed"] == 1 and chosen["safety"] == "off"
    snap = load(tmp_path / "sel" / "snaps" / best["snapshot"])
    kept = load(tmp_path / "sel" / "best.pt")
    assert all(torch.equal(kept["learner"]["leader"][k], v) for k, v in snap["learner"]["leader"].items())
    assert not (tmp_path / "plain" / "best.pt").exists()
    from policies.train_config import build_train_config, refuse_idle_keys
    with pytest.raises(ConfigError, match="run.select_episodes.*no effect"):
        refuse_idle_keys(build_train_config({"run": {"select_episodes": 10}}), {"run": {"select_episodes": 10}}, "t.toml")
    # the saved config of a run holds every key; a resume reads it without refusing the defaults it holds
    assert build_train_config({k: v for k, v in plain["config"].items() if k != "source"}).run.select_every_updates == 0


def test_episode_log_says_whether_the_shield_flew_and_how_close_two_vehicles_came(tmp_path):
    out = tmp_path / "r"
    assert train.main(["--smoke", "--out", str(out), "--max-updates", "5"]) == 0
    with open(out / "episodes.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert rows and all(r["shielded"] == "0" for r in rows)  # the smoke recipe flies no shield
    assert all(0.0 < float(r["min_separation"]) < 2000.0 for r in rows)
    # an older run's log (before the two columns) gains them, empty for its rows, when it is resumed
    with open(out / "episodes.csv", newline="") as fh:
        old = [r[:-2] for r in csv.reader(fh)]
    with open(out / "episodes.csv", "w", newline="") as fh:
        csv.writer(fh).writerows(old)
    assert train.main(["--smoke", "--out", str(out), "--resume", "--max-updates", "200"]) == 0
    with open(out / "episodes.csv", newline="") as fh:
        header, *body = list(csv.reader(fh))
    assert tuple(header) == train.EPISODE_FIELDS and all(len(r) == len(header) for r in body)
    assert [r[-2:] for r in body[:len(old) - 1]] == [["", ""]] * (len(old) - 1)
    assert len(body) > len(old) - 1 and all(r[-2] == "0" and float(r[-1]) > 0 for r in body[len(old) - 1:])


def test_a_log_of_other_columns_is_refused_on_resume(tmp_path):
    out = tmp_path / "r"
    assert train.main(["--smoke", "--out", str(out), "--max-updates", "5"]) == 0
    text = (out / "episodes.csv").read_text().splitlines()
    (out / "episodes.csv").write_text("\n".join(["episode,colour"] + text[1:]) + "\n")
    with pytest.raises(SystemExit, match="not those this trainer writes"):
        train.main(["--smoke", "--out", str(out), "--resume", "--max-updates", "10"])


def test_training_curve_reads_the_unshielded_episodes_apart(tmp_path):
    from policies.curves import plot_training_curve

    run = tmp_path / "run"
    run.mkdir()
    with open(run / "episodes.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(train.EPISODE_FIELDS)
        for e in range(1, 41):  # odd episodes shielded and successful; even ones alone, one in four successful
            alone = e % 2 == 0
            success = 0 if alone and e % 8 else 1
            w.writerow([e, 5, "world5", 10 * e, 100 * e, success, 0.5, 1.0, 300, 1 if success else 7, e, int(not alone),
                        2.5 if alone else 9.0])
    png = plot_training_curve(run, window=50)
    assert png.exists() and png.stat().st_size > 10_000
    summary = json.loads(png.with_suffix(".json").read_text())
    assert summary["final_window_unshielded"] == {"episodes": 20, "sr": 0.25, "fkr": 0.5}
    assert summary["final_window_sr"] == pytest.approx(25 / 40)  # 20 shielded and 5 of the 20 alone

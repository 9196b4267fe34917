"""`swarm-train`: AC-MASAC through the curriculum, with logs, atomic checkpoints and exact resume.

    swarm-train --config configs/train/acmasac.toml --out runs/NAME [--seed S] [--resume] [--smoke]

`run.algorithm` picks the method (policies.methods, docs/methods.md); one config per method under
configs/train/.

The loop: batched environments collect experience with the stochastic policy; every vectorised
step adds num_envs transitions to the current stage's sub-buffer and runs `updates_per_step`
gradient updates on a stage-proportional batch; finished episodes feed the curriculum window."""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from policies.acmasac import UPDATE_METRICS
from policies.checkpoint import load, save_atomic
from policies.selection import SelectionState, record, score_snapshot
from policies.curriculum import CurriculumManager
from policies.methods import build_learner
from policies.replay import StageReplay
from policies.train_config import refuse_idle_keys, TrainConfig, build_train_config, check_method_keys, load_train_config
from sim import rng
from sim.env import BatchedSwarmEnv
from sim.worlds import load_world
from swarm_bridge.safety import SafetyParams, filter_world_normalised

CHECKPOINT = "checkpoint.pt"
# shielded: the episode flew the training shield (its stage's shield not "off", and on a "fading" stage the episode's
# draw); min_separation: its closest approach of two vehicles (m). Both were added after the first runs: an older
# run's file gains them, empty for its earlier rows, when it is resumed (_open_logs).
EPISODE_FIELDS = ("episode", "stage", "world", "updates", "transitions", "success", "fkr", "return", "length", "outcome", "wall_s",
                  "shielded", "min_separation")


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                              cwd=Path(__file__).resolve().parents[1]).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _widen_csv(path: Path, fields: tuple[str, ...]) -> None:
    """An existing log whose header is a leading part of `fields` (a run begun before columns were added) gets the
    missing columns, empty in its rows, so that the rows appended now line up with its header. Written atomically."""
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows or tuple(rows[0]) == fields:
        return
    header = tuple(rows[0])
    if header != fields[:len(header)]:
        raise SystemExit(f"{path}: its columns {list(header)} are not those this trainer writes ({list(fields)}); "
                         "resume it with the code that began it")
    pad = [""] * (len(fields) - len(header))
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", newline="") as fh:
        csv.writer(fh).writerows([list(fields)] + [r + pad for r in rows[1:]])
    tmp.replace(path)


class Trainer:
    """Owns the learner, the replay, the curriculum and the environments of one run folder."""

    def __init__(self, cfg: TrainConfig, out: Path) -> None:
        self.cfg, self.out = cfg, out
        out.mkdir(parents=True, exist_ok=True)
        torch.set_num_threads(cfg.run.threads)
        torch.manual_seed(cfg.run.seed)
        self.max_followers = load_world(cfg.curriculum.worlds[-1]).max_followers  # (reads TOML only: no RNG)
        self.learner = build_learner(cfg.run.algorithm, cfg.sac, cfg.mlp, self.max_followers)
        obs_dim = load_world(cfg.curriculum.worlds[0], observation_profile=cfg.run.profile).obs_dim
        c = cfg.curriculum
        self.replay = StageReplay(len(c.worlds), cfg.run.replay_capacity, self.max_followers, obs_dim, c.rho_base, c.rho_decay, c.rho_min)
        self.curriculum = CurriculumManager(c)
        self._shield_params = SafetyParams(d_safe=cfg.run.shield_d_safe)
        self.np_rng = np.random.default_rng(cfg.run.seed)
        self.updates = self.transitions = self.episodes = 0
        self.wall_s = 0.0  # accumulated over sessions
        self.actor_frozen_until = 0  # update count before which only the critic learns (post-transfer warm-up)
        self.finished = False
        self.curriculum_complete = False  # run.after_curriculum = "continue": the last stage is done, training goes on
        self.selection = SelectionState()  # run.select_every_updates: the in-run validation selection (policies.selection)
        self._make_env()

    # -- environments --------------------------------------------------------------------------
    def _make_env(self) -> None:
        r = self.cfg.run
        match = self.curriculum.speed_match
        self.world = load_world(self.curriculum.world, observation_profile=r.profile,
                                **({} if match is None else {"leader_speed_match": match}))
        self.env = BatchedSwarmEnv(self.world, r.num_envs)
        self.shield_on = np.ones(r.num_envs, dtype=bool)  # a "fading" stage: which environments' episodes fly the shield
        # training seeds: derived from (run seed, stage); evaluation uses a disjoint base (policies.evaluate)
        self.obs = self.env.reset(seeds=rng.derive_seed(np.uint64(r.seed), np.uint64(self.curriculum.stage),
                                                        np.arange(r.num_envs, dtype=np.uint64)))

    # -- persistence ---------------------------------------------------------------------------
    def state(self) -> dict:
        return {"version": 1, "config": self.cfg.to_dict(), "learner": self.learner.full_state(), "replay": self.replay.state_dict(),
                "curriculum": self.curriculum.state_dict(), "env": self.env.state_dict(), "obs": self.obs,
                "counters": self._counters(),
                "torch_rng": torch.get_rng_state(), "np_rng": self.np_rng.bit_generator.state, "commit": git_commit()}

    def _counters(self) -> dict:
        return {"updates": self.updates, "transitions": self.transitions, "episodes": self.episodes,
                "wall_s": self.wall_s, "finished": self.finished, "actor_frozen_until": self.actor_frozen_until,
                "curriculum_complete": self.curriculum_complete, "selection": self.selection.to_dict(),
                "shield_on": self.shield_on.tolist()}

    def save(self, name: str = CHECKPOINT) -> None:
        save_atomic(self.state(), self.out / name)

    def save_snapshot(self) -> Path:
        """A policy-only snapshot, snaps/policy_u<updates>.pt: enough for swarm-eval, swarm-export and
        scripts/select_checkpoint.py, without the replay (a full checkpoint is ~100 MB)."""
        path = self.out / "snaps" / f"policy_u{self.updates:07d}.pt"
        path.parent.mkdir(exist_ok=True)
        save_atomic({"version": 1, "snapshot": True, "config": self.cfg.to_dict(), "learner": self.learner.policy_state(),
                     "curriculum": self.curriculum.state_dict(), "commit": git_commit(), "counters": self._counters()}, path)
        return path

    def restore(self, s: dict) -> None:
        self.curriculum.load_state_dict(s["curriculum"])
        self._make_env()
        if self.curriculum.stage > 1:
            self.learner.transfer()  # same module layout as when saved; the weights come next
        self.learner.load_full_state(s["learner"])
        self.replay.load_state_dict(s["replay"])
        self.env.load_state_dict(s["env"])
        self.obs = s["obs"]
        c = s["counters"]
        self.updates, self.transitions, self.episodes, self.wall_s, self.finished = (
            c["updates"], c["transitions"], c["episodes"], c["wall_s"], c["finished"])
        self.actor_frozen_until = c.get("actor_frozen_until", 0)
        self.curriculum_complete = c.get("curriculum_complete", False)
        self.selection = SelectionState.from_dict(c.get("selection"))
        if "shield_on" in c:
            self.shield_on = np.asarray(c["shield_on"], dtype=bool)
        saved_warmup = s["config"]["run"].get("critic_warmup_updates", 1000)
        if self.actor_frozen_until and saved_warmup != self.cfg.run.critic_warmup_updates:
            # a resume that changes the warm-up applies it to the stage in progress too
            self.actor_frozen_until += self.cfg.run.critic_warmup_updates - saved_warmup
        torch.set_rng_state(s["torch_rng"])
        self.np_rng.bit_generator.state = s["np_rng"]

    # -- logging -------------------------------------------------------------------------------
    def _open_logs(self) -> None:
        path = self.out / "episodes.csv"
        new = not path.exists()
        if not new:
            _widen_csv(path, EPISODE_FIELDS)
        self._ep_fh = open(path, "a", newline="")
        self._ep_csv = csv.writer(self._ep_fh)
        if new:
            self._ep_csv.writerow(EPISODE_FIELDS)
        upath = self.out / "updates.csv"
        unew = not upath.exists()
        self._up_fh = open(upath, "a", newline="")
        self._up_csv = csv.writer(self._up_fh)
        if unew:
            self._up_csv.writerow(("updates", "stage", "wall_s", "updates_per_s") + UPDATE_METRICS)
        try:
            from torch.utils.tensorboard import SummaryWriter
            self.tb = SummaryWriter(str(self.out / "tb"))
        except ImportError:  # tensorboard is in the train extra; logs still go to CSV
            self.tb = None

    def truncate_logs(self) -> None:
        """Drop log rows written after the checkpoint being resumed, so no episode is counted twice."""
        for name, col, limit in (("episodes.csv", "episode", self.episodes), ("updates.csv", "updates", self.updates)):
            path = self.out / name
            if not path.exists():
                continue
            with open(path, newline="") as fh:
                rows = list(csv.reader(fh))
            if not rows:
                continue
            k = rows[0].index(col)
            keep = [rows[0]] + [r for r in rows[1:] if int(float(r[k])) <= limit]
            tmp = path.with_suffix(".tmp")
            with open(tmp, "w", newline="") as fh:
                csv.writer(fh).writerows(keep)
            tmp.replace(path)

    def _close_logs(self) -> None:
        self._ep_fh.close()
        self._up_fh.close()
        if self.tb:
            self.tb.close()

    # -- the loop ------------------------------------------------------------------------------
    def _shielded(self, act: np.ndarray) -> np.ndarray:
        """A shielded stage: the normalised actions after the onboard separation filter (d_safe = run.shield_d_safe),
        as the vehicles would fly them."""
        return filter_world_normalised(self.env, act, self._shield_params)

    def _behaviour(self, zl: np.ndarray, zf: np.ndarray, fm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(flown, learnt): the normalised actions the world steps and those the replay stores. Uniform random during
        stage 1's warm-up, else the policy's sample (its mean with run.explore = false); on a shielded stage the world
        flies them through the separation filter, and the replay keeps the filtered action ("flown") or the policy's
        own ("proposed", penalised in `_shield_penalty`); on a "fading" stage only the environments whose episode
        drew the shield (`shield_on`, `_draw_shield`) fly and store the filtered action."""
        r = self.cfg.run
        if self.curriculum.stage == 1 and self.transitions < r.warmup_transitions:
            act = self.np_rng.uniform(-1, 1, (r.num_envs, 1 + self.max_followers, 2)) * np.concatenate(
                [np.ones((r.num_envs, 1, 1)), fm[..., None]], axis=1)
        else:
            act = self.learner.act(zl, zf, fm, deterministic=not r.explore)
        shield = self.curriculum.shield
        if shield == "off":
            return act, act
        flown = self._shielded(act)
        if shield == "fading":
            flown = np.where(self.shield_on[:, None, None], flown, act)
        return flown, (act if shield == "proposed" else flown)

    def _draw_shield(self, env_index: int) -> None:
        """A "fading" stage: whether environment `env_index`'s next episode flies the shield, with probability
        1 - k / run.shield_fade_episodes (k: the stage's finished episodes), from the run's own generator (so that a
        resume draws the same)."""
        p = max(0.0, 1.0 - self.curriculum.stage_episodes / self.cfg.run.shield_fade_episodes)
        self.shield_on[env_index] = p > 0 and self.np_rng.random() < p

    def _shield_penalty(self, flown: np.ndarray, learnt: np.ndarray, fm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-step reward penalties (leader (E,), followers (E, F)) for the filter's change to the stored action:
        zero unless the stage's shield is "proposed" (then coef x the change's Euclidean norm, normalised units)."""
        r = self.cfg.run
        if self.curriculum.shield != "proposed":  # stored = flown: nothing to pay, no work per step
            return np.zeros(flown.shape[0]), np.zeros(fm.shape)
        change = np.linalg.norm(learnt.astype(np.float64) - flown, axis=-1)  # (E, 1 + F)
        return r.shield_penalty_leader * change[:, 0], r.shield_penalty_follower * change[:, 1:] * fm

    def request_stop(self, *_: object) -> None:
        """SIGTERM/SIGINT handler: finish the current update, checkpoint, exit cleanly."""
        self._stop = True

    def run(self) -> None:
        r, cur = self.cfg.run, self.curriculum
        self._stop = False
        self._open_logs()
        start = time.monotonic()
        wall0 = self.wall_s
        last_ckpt = last_log = last_snap = start
        upd_at_log, t_at_log = self.updates, start
        metrics: dict[str, float] = {}
        try:
            while not self.finished:
                now = time.monotonic()
                self.wall_s = wall0 + (now - start)
                if self._stop:
                    print(f"[train] stop requested; checkpointing at {self.updates} updates (resume with --resume)", flush=True)
                    break
                if self.wall_s >= r.max_minutes * 60 or (r.max_updates and self.updates >= r.max_updates):
                    print(f"[train] budget reached ({self.wall_s / 60:.1f} min, {self.updates} updates); checkpointing", flush=True)
                    break
                zl, zf, fm = self.obs
                act, learnt = self._behaviour(zl, zf, fm)
                res = self.env.step(act)
                info = res.info
                pen_l, pen_f = self._shield_penalty(act, learnt, fm)
                self.replay.add(cur.stage, {"zl": zl, "zf": zf, "fm": fm, "al": learnt[:, 0], "af": learnt[:, 1:],
                                            "rl": res.reward_leader - pen_l, "rf": res.reward_followers - pen_f,
                                            "nzl": info["final_obs_leader"], "nzf": info["final_obs_followers"], "nfm": fm,
                                            "term": res.terminated.astype(np.float32)})
                self.transitions += r.num_envs
                self.obs = (res.obs_leader, res.obs_followers, res.follower_mask)
                stage_done = self._episodes(info) if "episode" in info else False
                if self.transitions >= r.warmup_transitions or cur.stage > 1:
                    for _ in range(r.updates_per_step):
                        batch = self.replay.sample(cur.stage, self.cfg.sac.batch_size, self.world.followers)
                        metrics = self.learner.update(batch, update_actor=self.updates >= self.actor_frozen_until)
                        self.updates += 1
                now = time.monotonic()
                if now - last_log >= r.log_every_s:
                    rate = (self.updates - upd_at_log) / max(now - t_at_log, 1e-9)
                    self._progress(rate, metrics)
                    upd_at_log, t_at_log, last_log = self.updates, now, now
                if stage_done:
                    self._change_stage()
                    last_ckpt = time.monotonic()
                elif now - last_ckpt >= r.checkpoint_every_s:
                    self.save()
                    last_ckpt = now
                if r.snapshot_every_s > 0 and now - last_snap >= r.snapshot_every_s:
                    self.save_snapshot()
                    last_snap = now
                self._select_if_due()
        finally:
            self.wall_s = wall0 + (time.monotonic() - start)
            self.save()
            self._close_logs()
        if self.finished:
            (self.out / "curriculum.json").write_text(json.dumps(self.curriculum.history, indent=2))
            print(f"[train] curriculum complete: {json.dumps(self.curriculum.history)}", flush=True)

    def _select_if_due(self) -> None:
        """run.select_every_updates: in the last stage, score the policy on validation seeds every N updates and keep
        the best as best.pt (policies.selection). The first point is N updates into the stage."""
        r, cur = self.cfg.run, self.curriculum
        if not r.select_every_updates or not cur.final:
            return
        if self.selection.next_at == 0:
            self.selection.next_at = self.updates + r.select_every_updates
        if self.updates < self.selection.next_at:
            return
        self.selection.next_at += r.select_every_updates
        snap = self.save_snapshot()
        row = score_snapshot(snap, cur.world, r.select_episodes, r.select_seed)
        best = record(self.out, self.selection, row, snap)
        print(f"[train] validation at {self.updates} updates ({cur.world}, seed {r.select_seed}, {r.select_episodes} "
              f"episodes, filter off): SR {row['sr']:.2f} FKR {row['fkr']:.3f} median min separation "
              f"{row['min_sep_median']:.1f} m{' -> best.pt' if best else ''} (best: {self.selection.best_name})", flush=True)

    def _episodes(self, info: dict) -> bool:
        ep = info["episode"]
        stage_done = False
        fading = self.curriculum.shield == "fading"
        for i in np.flatnonzero(ep["done"]):
            self.episodes += 1
            ret = float(ep["return_total"][i])
            shielded = self.curriculum.shield != "off" and (not fading or bool(self.shield_on[i]))  # before the next draw
            sep = float(ep["min_separation"][i])
            row = (self.episodes, self.curriculum.stage, self.curriculum.world, self.updates, self.transitions, int(ep["success"][i]),
                   round(float(ep["fkr"][i]), 4), round(ret, 2), int(ep["length"][i]), int(ep["outcome"][i]), round(self.wall_s, 1),
                   int(shielded), round(sep, 2) if np.isfinite(sep) else "")
            self._ep_csv.writerow(row)
            if self.tb:
                self.tb.add_scalar("episode/return", ret, self.episodes)
                self.tb.add_scalar("episode/success", float(ep["success"][i]), self.episodes)
                self.tb.add_scalar("episode/fkr", float(ep["fkr"][i]), self.episodes)
            # (decision) the CV criterion reads the leader's return: the mission's own signal. The team
            # return grows with episode length through the followers' per-step rewards, so its CV
            # measures how far the goal was, not how stable the policy is.
            stage_done |= self.curriculum.record(bool(ep["success"][i]), float(ep["fkr"][i]), float(ep["return_leader"][i]),
                                                 judged=not (fading and self.shield_on[i]))
            if fading:
                self._draw_shield(i)
        self._ep_fh.flush()
        return stage_done and not self.curriculum_complete

    def _progress(self, rate: float, metrics: dict[str, float]) -> None:
        cur, r = self.curriculum, self.cfg.run
        w = cur.window_stats()
        cap = cur.cfg.max_episodes_per_stage[cur.stage - 1]
        eta_budget = max(r.max_minutes * 60 - self.wall_s, 0)
        print(f"[train] stage {cur.stage}/{len(cur.cfg.worlds)} ({cur.world}) ep {cur.stage_episodes}/{cap} "
              f"total ep {self.episodes} | window SR {w['sr']:.2f} FKR {w['fkr']:.2f} CV {w['cv']:.2f} | "
              f"updates {self.updates} ({rate:.1f}/s) transitions {self.transitions} | "
              f"alpha L {metrics.get('alpha_leader', float('nan')):.3f} F {metrics.get('alpha_follower', float('nan')):.3f} | "
              f"elapsed {self.wall_s / 60:.1f} min, budget left {eta_budget / 60:.1f} min"
              + (f" | shield on {self.shield_on.mean():.0%} of envs" if cur.shield == "fading" else ""), flush=True)
        self._up_csv.writerow((self.updates, cur.stage, round(self.wall_s, 1), round(rate, 2)) +
                              tuple(round(metrics.get(k, float("nan")), 5) for k in UPDATE_METRICS))
        self._up_fh.flush()
        if self.tb:
            for k, v in metrics.items():
                self.tb.add_scalar(f"update/{k}", v, self.updates)
            self.tb.add_scalar("update/updates_per_s", rate, self.updates)

    def _change_stage(self) -> None:
        cur = self.curriculum
        done_stage = cur.stage
        self.save(f"stage{done_stage}.pt")
        if not cur.advance():
            if self.cfg.run.after_curriculum == "continue":
                self.curriculum_complete = True
                (self.out / "curriculum.json").write_text(json.dumps(cur.history, indent=2))
                print(f"[train] final stage {done_stage} done at {self.updates} updates; training on in {cur.world} "
                      f"to run.max_updates = {self.cfg.run.max_updates}", flush=True)
                self.save()
                return
            self.finished = True
            print(f"[train] final stage {done_stage} done", flush=True)
            return
        if self.cfg.run.critic_transfer == "reinit":
            print(f"[train] stage {done_stage} -> {cur.stage} ({cur.world}): actors and alphas kept, critics re-initialised", flush=True)
            self.learner.transfer()
            self.actor_frozen_until = self.updates + self.cfg.run.critic_warmup_updates
        else:
            # (decision, run.critic_transfer = "keep") the attention critic takes any follower count,
            # so the trained one carries over; with it no warm-up is needed.
            print(f"[train] stage {done_stage} -> {cur.stage} ({cur.world}): actors, alphas and critics kept", flush=True)
        self._make_env()
        self.save()


def apply_overrides(cfg: TrainConfig, items: list[str]) -> TrainConfig:
    """Apply `table.key=value` overrides, validated as if they had been in the file."""
    import tomllib

    doc = {k: v for k, v in cfg.to_dict().items() if k != "source"}
    written: dict[str, dict] = {}
    for item in items:
        key, sep, value = item.partition("=")
        table, dot, name = key.strip().partition(".")
        if not sep or not dot or table not in doc:
            raise SystemExit(f"swarm-train: --set {item!r}: expected TABLE.KEY=VALUE with TABLE one of {sorted(doc)}")
        try:
            doc[table][name] = tomllib.loads(f"v = {value.strip()}")["v"]
        except tomllib.TOMLDecodeError as exc:
            raise SystemExit(f"swarm-train: --set {item!r}: the value is not TOML: {exc}") from exc
        written.setdefault(table, {})[name] = doc[table][name]
    cur_set = written.get("curriculum", {})
    for key in ("leader_speed_match", "shield"):
        if "worlds" in cur_set and key not in cur_set:
            del doc["curriculum"][key]  # new worlds, as in a file: each world's own reward option, no shield
    where = f"{cfg.source} (with --set {' '.join(items)})"
    out = build_train_config(doc, where)
    check_method_keys(out.run.algorithm, written, where)
    refuse_idle_keys(out, written, where)
    out.source = cfg.source
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="swarm-train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/train/acmasac.toml")
    ap.add_argument("--out", required=True, help="run folder (checkpoints, CSV and TensorBoard logs)")
    ap.add_argument("--resume", action="store_true", help="continue the run in --out exactly where it stopped")
    ap.add_argument("--seed", type=int, help="override run.seed (a new run; with --resume it must equal the saved seed)")
    ap.add_argument("--smoke", action="store_true", help="a tiny run (a few hundred steps) for tests")
    ap.add_argument("--max-minutes", type=float, help="override run.max_minutes")
    ap.add_argument("--max-updates", type=int, help="override run.max_updates")
    ap.add_argument("--set", action="append", default=[], metavar="TABLE.KEY=VALUE",
                    help="override a config key (TOML value syntax), also on --resume, "
                         "e.g. curriculum.max_episodes_per_stage=[400,300,300,300,9000]")
    args = ap.parse_args(argv)
    out = Path(args.out)
    if args.resume:
        state = load(out / CHECKPOINT)
        cfg = build_train_config({k: v for k, v in state["config"].items() if k != "source"}, f"{out / CHECKPOINT} (saved config)")
        cfg.source = state["config"]["source"]
    else:
        if (out / CHECKPOINT).exists():
            print(f"swarm-train: {out / CHECKPOINT} exists; pass --resume to continue it or choose another --out", file=sys.stderr)
            return 2
        cfg = load_train_config(args.config)
    if args.set:
        cfg = apply_overrides(cfg, args.set)
    if args.seed is not None:
        if args.seed < 0:
            print(f"swarm-train: --seed {args.seed}: expected an integer >= 0", file=sys.stderr)
            return 2
        if args.resume and args.seed != cfg.run.seed:
            print(f"swarm-train: --seed {args.seed}: the run in {out} was started with seed {cfg.run.seed}; "
                  "a resume keeps it", file=sys.stderr)
            return 2
        cfg.run.seed = args.seed
    if args.smoke:
        cfg.run.num_envs, cfg.run.warmup_transitions, cfg.run.max_updates = 4, 256, min(cfg.run.max_updates or 40, 40)
        cfg.sac.batch_size = 32
        cfg.run.log_every_s = 1.0
    if args.max_minutes is not None:
        cfg.run.max_minutes = args.max_minutes
    if args.max_updates is not None:
        cfg.run.max_updates = args.max_updates
    trainer = Trainer(cfg, out)
    if args.resume:
        trainer.restore(state)
        print(f"[train] resumed {out} at stage {trainer.curriculum.stage}, {trainer.updates} updates, "
              f"{trainer.episodes} episodes", flush=True)
        trainer.truncate_logs()
        with open(out / "resumes.jsonl", "a") as fh:  # what each session changed, for the record
            fh.write(json.dumps({"argv": sys.argv, "commit": git_commit(), "updates": trainer.updates, "set": args.set}) + "\n")
    else:
        (out / "config.json").write_text(json.dumps(cfg.to_dict() | {"commit": git_commit(), "argv": sys.argv}, indent=2, default=list))
    import signal

    for sig in (signal.SIGTERM, signal.SIGINT):  # background jobs ignore SIGINT, so SIGTERM is the stop signal
        signal.signal(sig, trainer.request_stop)
    trainer.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())

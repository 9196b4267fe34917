"""Teaching the AC-MASAC actors the formation teacher (policies.teacher) by DAgger, in the safe world.

    python -m policies.distill --out runs/distill/s1 --seed 1 [--rounds 40] [--max-minutes 60] [--resume]
    python -m policies.distill --teacher-only            # score the teacher itself and stop

Why: reward alone, on this project's 2-core CPU budget, did not teach a policy to keep its distance and its
formation at once (docs/safety.md, section 4: the best run flew SR 0.73 without the filter). The teacher flies
the safe world from the same observations the actors get, so the actors can copy it. DAgger (Ross, Gordon and
Bagnell, "A Reduction of Imitation Learning and Structured Prediction to No-Regret Online Learning", AISTATS
2011): each round flies the worlds with the student's own actions (the teacher's, with a probability that falls
round by round), labels every state it visits with the teacher's action, adds them to a dataset and fits the
student to the whole dataset. Copying only the teacher's own flights (behaviour cloning) would teach the student
nothing about the states its own small errors lead to.

Labels: the teacher reads the noise-free observations (`BatchedSwarmEnv.true_observation`; a privileged teacher,
as in Chen, Zhou, Koltun and Kraehenbuehl, "Learning by Cheating", CoRL 2019), the student the noisy ones it will
fly with. At the world's noise (0.1 on every component, headings included) the teacher's own actions from noisy
and from noise-free observations differ by a mean squared 0.12 (followers' u) and 0.10 (omega) in normalised
units, a floor that a fit to noisy labels cannot go below (`labels = "observed"` keeps them).

What is fitted: the deterministic action tanh(mu) of each actor, to the teacher's normalised action, by squared
error (followers masked by the follower mask), and log sigma towards LOG_STD_TARGET so that the stochastic policy
a later swarm-train fine-tune starts from is narrow. The networks are exactly swarm-train's (the --config's
[sac]), so the snapshots this writes (out/snaps/policy_r<round>.pt) are read by swarm-eval, swarm-export,
scripts/select_checkpoint.py and scripts/safety_report.py as any swarm-train snapshot is.

Selection: every --select-every rounds the student flies --select-episodes world5 episodes of validation seed 1
(filter off); out/selection.json lists each score and the best (highest SR, then FKR), never on the seeds the
results report (seed 0). State (student, optimiser, round, dataset, random generators) is checkpointed
atomically to out/checkpoint.pt every round, so --resume goes on where a stopped run ended."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from policies.checkpoint import load, save_atomic
from policies.evaluate import TorchSwarmPolicy, evaluate
from policies.methods import build_learner
from policies.teacher import FormationTeacher
from policies.train import apply_overrides, git_commit
from policies.train_config import TrainConfig, load_train_config
from sim import rng
from sim.config_schema import ConfigError
from sim.contract import unscale_action
from sim.env import BatchedSwarmEnv
from sim.worlds import load_world

LOG_STD_TARGET = -2.0  # a narrow policy: sigma 0.14 in pre-tanh units
VALIDATION_SEED = 1  # as swarm-train's in-run selection (policies.selection)


@dataclass(frozen=True)
class DistillSettings:
    """One run's settings (saved in its checkpoint; a resume keeps them)."""

    worlds: tuple[str, ...] = ("world1", "world2", "world3", "world4", "world5")
    world_weights: tuple[float, ...] = (0.1, 0.1, 0.15, 0.2, 0.45)  # the share of each round's environments
    num_envs: int = 64
    steps_per_round: int = 250
    grad_steps_per_round: int = 200
    batch: int = 256
    lr: float = 1e-3
    lr_final: float = 1e-4  # cosine decay over --rounds
    rounds: int = 40
    teacher_mix_start: float = 1.0  # probability that the teacher's action is flown, in round 0
    teacher_mix_rounds: int = 8  # ... falling linearly to 0 by this round
    dataset_size: int = 400_000
    select_every: int = 4
    select_episodes: int = 100
    labels: str = "true"  # the teacher labels from "true" (noise-free) or "observed" (the student's noisy) observations


class Dataset:
    """A ring of labelled states: z_L, z_F, follower mask, the teacher's normalised actions (1 + F, 2)."""

    def __init__(self, size: int, followers: int, dim: int) -> None:
        self.zl = np.zeros((size, dim), np.float32)
        self.zf = np.zeros((size, followers, dim), np.float32)
        self.fm = np.zeros((size, followers), bool)
        self.target = np.zeros((size, 1 + followers, 2), np.float32)
        self.size, self.n, self.head = size, 0, 0

    def add(self, zl: np.ndarray, zf: np.ndarray, fm: np.ndarray, target: np.ndarray) -> None:
        idx = (self.head + np.arange(len(zl))) % self.size
        self.zl[idx], self.zf[idx], self.fm[idx], self.target[idx] = zl, zf, fm, target
        self.head = int((self.head + len(zl)) % self.size)
        self.n = min(self.n + len(zl), self.size)

    def sample(self, gen: np.random.Generator, b: int) -> tuple[torch.Tensor, ...]:
        i = gen.integers(0, self.n, b)
        return (torch.from_numpy(self.zl[i]), torch.from_numpy(self.zf[i]), torch.from_numpy(self.fm[i]),
                torch.from_numpy(self.target[i]))

    def state_dict(self) -> dict:
        n = self.n
        return {"zl": self.zl[:n].copy(), "zf": self.zf[:n].copy(), "fm": self.fm[:n].copy(),
                "target": self.target[:n].copy(), "head": self.head}

    def load_state_dict(self, s: dict) -> None:
        n = len(s["zl"])
        self.zl[:n], self.zf[:n], self.fm[:n], self.target[:n] = s["zl"], s["zf"], s["fm"], s["target"]
        self.n, self.head = n, int(s["head"])


def imitation_loss(learner: nn.Module, zl: torch.Tensor, zf: torch.Tensor, fm: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Squared error of both actors' deterministic actions to the targets, plus the log sigma pull."""
    mu_l, ls_l = learner.leader(zl, zf, fm)
    mu_f, ls_f = learner.follower(zl, zf, fm)
    w = fm.unsqueeze(-1).float()
    n_f = w.sum().clamp(min=1.0) * 2
    act = ((torch.tanh(mu_l) - target[:, 0]) ** 2).mean() + (((torch.tanh(mu_f) - target[:, 1:]) ** 2) * w).sum() / n_f
    spread = ((ls_l - LOG_STD_TARGET) ** 2).mean() + (((ls_f - LOG_STD_TARGET) ** 2) * w).sum() / n_f
    return act + 0.01 * spread


class Distiller:
    """Owns the student, the teacher, the dataset and the environments of one run folder."""

    def __init__(self, cfg: TrainConfig, settings: DistillSettings, out: Path) -> None:
        self.cfg, self.s, self.out = cfg, settings, out
        out.mkdir(parents=True, exist_ok=True)
        torch.set_num_threads(cfg.run.threads)
        torch.manual_seed(cfg.run.seed)
        worlds = [load_world(w, observation_profile=cfg.run.profile) for w in settings.worlds]
        self.max_followers = max(w.max_followers for w in worlds)
        if any(w.max_followers != self.max_followers for w in worlds):
            raise ConfigError("every distillation world must pad to the same max_followers")
        self.learner = build_learner(cfg.run.algorithm, cfg.sac, cfg.mlp, self.max_followers)
        self.opt = torch.optim.Adam(list(self.learner.leader.parameters()) + list(self.learner.follower.parameters()),
                                    lr=settings.lr)
        counts = np.maximum(1, np.round(np.asarray(settings.world_weights) / sum(settings.world_weights)
                                        * settings.num_envs)).astype(int)
        self.envs = [BatchedSwarmEnv(w, int(c)) for w, c in zip(worlds, counts)]
        self.data = Dataset(settings.dataset_size, self.max_followers, worlds[0].obs_dim)
        self.teacher = FormationTeacher()
        self.np_rng = np.random.default_rng(cfg.run.seed)
        self.round, self.wall_s, self.history = 0, 0.0, []
        # training seeds as swarm-train derives them (run seed, a stream per world), apart from evaluation's
        self.obs = [env.reset(seeds=rng.derive_seed(np.uint64(cfg.run.seed), np.uint64(100 + k),
                                                    np.arange(env.num_envs, dtype=np.uint64)))
                    for k, env in enumerate(self.envs)]
        self._stop = False

    # -- persistence ---------------------------------------------------------------------------
    def snapshot(self) -> Path:
        path = self.out / "snaps" / f"policy_r{self.round:04d}.pt"
        path.parent.mkdir(exist_ok=True)
        save_atomic({"version": 1, "snapshot": True, "config": self.cfg.to_dict(), "learner": self.learner.policy_state(),
                     "commit": git_commit(), "distill": asdict(self.s), "counters": {"rounds": self.round, "updates": 0}}, path)
        return path

    def save(self) -> None:
        save_atomic({"config": self.cfg.to_dict(), "settings": asdict(self.s), "learner": self.learner.policy_state(),
                     "opt": self.opt.state_dict(), "round": self.round, "wall_s": self.wall_s, "history": self.history,
                     "data": self.data.state_dict(), "envs": [e.state_dict() for e in self.envs], "obs": self.obs,
                     "rng": self.np_rng.bit_generator.state, "torch_rng": torch.get_rng_state()}, self.out / "checkpoint.pt")

    def restore(self, st: dict) -> None:
        self.learner.leader.load_state_dict(st["learner"]["leader"])
        self.learner.follower.load_state_dict(st["learner"]["follower"])
        self.opt.load_state_dict(st["opt"])
        self.round, self.wall_s, self.history = st["round"], st["wall_s"], st["history"]
        self.data.load_state_dict(st["data"])
        for env, es in zip(self.envs, st["envs"]):
            env.load_state_dict(es)
        self.obs = st["obs"]
        self.np_rng.bit_generator.state = st["rng"]
        torch.set_rng_state(st["torch_rng"])

    # -- one round -------------------------------------------------------------------------------
    def _student_actions(self, zl: np.ndarray, zf: np.ndarray, fm: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            zl_t, zf_t, fm_t = (torch.as_tensor(zl, dtype=torch.float32), torch.as_tensor(zf, dtype=torch.float32),
                                torch.as_tensor(fm, dtype=torch.bool))
            mu_l, _ = self.learner.leader(zl_t, zf_t, fm_t)
            mu_f, _ = self.learner.follower(zl_t, zf_t, fm_t)
            return torch.cat([torch.tanh(mu_l).unsqueeze(1), torch.tanh(mu_f)], dim=1).numpy().astype(np.float64)

    def fly(self) -> None:
        """steps_per_round steps of every world, flown by the mix, labelled by the teacher."""
        s = self.s
        mix = s.teacher_mix_start * max(0.0, 1.0 - self.round / max(s.teacher_mix_rounds, 1))
        for k, env in enumerate(self.envs):
            zl, zf, fm = self.obs[k]
            for _ in range(s.steps_per_round):
                seen = env.true_observation() if s.labels == "true" else (zl, zf, fm)
                label = unscale_action(self.teacher.act_batch(*seen), env.roles)
                flown = self._student_actions(zl, zf, fm) if mix < 1.0 else label
                if 0.0 < mix < 1.0:
                    flown = np.where((self.np_rng.random(env.num_envs) < mix)[:, None, None], label, flown)
                self.data.add(zl, zf, fm, np.clip(label, -1.0, 1.0))
                res = env.step(np.clip(flown, -1.0, 1.0))
                zl, zf, fm = res.obs_leader, res.obs_followers, res.follower_mask
            self.obs[k] = (zl, zf, fm)

    def fit(self) -> float:
        s = self.s
        frac = min(self.round / max(s.rounds - 1, 1), 1.0)
        lr = s.lr_final + 0.5 * (s.lr - s.lr_final) * (1.0 + np.cos(np.pi * frac))
        for g in self.opt.param_groups:
            g["lr"] = lr
        self.learner.train()
        total = 0.0
        for _ in range(s.grad_steps_per_round):
            loss = imitation_loss(self.learner, *self.data.sample(self.np_rng, s.batch))
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            self.opt.step()
            total += float(loss.detach())
        self.learner.eval()
        return total / s.grad_steps_per_round

    def select(self, path: Path) -> dict:
        summary, _ = evaluate(TorchSwarmPolicy(path), "world5", self.s.select_episodes, VALIDATION_SEED, progress=False)
        row = {"round": self.round, "snapshot": str(path), "sr": summary["sr"], "fkr": summary["fkr"],
               "vehicle_collision": summary["collisions_by_cause"]["vehicle_collision"],
               "median_min_separation": summary["min_separation"]["median"],
               "mean_success_length": summary["mean_success_length"]}
        self.history.append(row)
        best = max(self.history, key=lambda r: (r["sr"], r["fkr"]))
        doc = {"validation": {"world": "world5", "seed": VALIDATION_SEED, "episodes": self.s.select_episodes,
                              "safety": "off"}, "scores": self.history, "best": best}
        tmp = self.out / "selection.json.tmp"
        tmp.write_text(json.dumps(doc, indent=1))
        tmp.replace(self.out / "selection.json")
        return row

    def run(self, max_minutes: float) -> None:
        signal.signal(signal.SIGTERM, lambda *_: setattr(self, "_stop", True))
        signal.signal(signal.SIGINT, lambda *_: setattr(self, "_stop", True))
        t_start = time.monotonic()
        while self.round < self.s.rounds and not self._stop:
            t0 = time.monotonic()
            self.fly()
            loss = self.fit()
            self.round += 1
            msg = ""
            if self.round % self.s.select_every == 0 or self.round == self.s.rounds:
                row = self.select(self.snapshot())
                msg = (f" | val SR {row['sr']:.2f} FKR {row['fkr']:.3f} vcol {row['vehicle_collision']} "
                       f"sep {row['median_min_separation']:.1f} m")
            dt = time.monotonic() - t0
            self.wall_s += dt
            self.save()
            left = (self.s.rounds - self.round) * dt
            print(f"[distill] round {self.round}/{self.s.rounds} loss {loss:.4f} data {self.data.n} | {dt:.0f} s/round, "
                  f"ETA {left / 60:.0f} min{msg}", flush=True)
            if (time.monotonic() - t_start) / 60 > max_minutes:
                print(f"[distill] --max-minutes {max_minutes} reached; resume with --resume", flush=True)
                break


def plot_selection(run: Path, png: Path, mark_round: int | None = None) -> Path:
    """The run's validation scores by round (SR, FKR and vehicle collisions of selection.json) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    doc = json.loads((run / "selection.json").read_text())
    rows = doc["scores"]
    r = [x["round"] for x in rows]
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    a1.plot(r, [x["sr"] for x in rows], "o-", label="SR")
    a1.plot(r, [x["fkr"] for x in rows], "s-", label="FKR")
    a1.set_ylim(0, 1)
    a1.legend()
    a1.set_title(f"{run.name}: DAgger rounds, validation (world5, seed {doc['validation']['seed']}, "
                 f"{doc['validation']['episodes']} episodes, filter off)")
    a2.bar(r, [x["vehicle_collision"] for x in rows], width=1.5)
    a2.set_ylabel("vehicle collisions")
    a2.set_xlabel("round")
    for ax in (a1, a2):
        if mark_round is not None:
            ax.axvline(mark_round, color="k", ls="--", lw=0.8)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png


def _settings(args: argparse.Namespace, saved: dict | None) -> DistillSettings:
    s = DistillSettings(**{k: tuple(v) if isinstance(v, list) else v for k, v in saved.items()}) if saved else DistillSettings()
    changes = {} if args.rounds is None else {"rounds": args.rounds}
    for item in getattr(args, "set", None) or []:
        key, sep, value = item.partition("=")
        if not sep or key not in DistillSettings.__dataclass_fields__:
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE with KEY one of {sorted(DistillSettings.__dataclass_fields__)}")
        default = getattr(DistillSettings(), key)
        try:
            changes[key] = (tuple(type(default[0])(x) for x in value.split(",")) if isinstance(default, tuple)
                            else type(default)(value))
        except ValueError as exc:
            raise ConfigError(f"--set {item!r}: {exc}") from exc
    if changes:
        s = DistillSettings(**(asdict(s) | changes))
    if len(s.world_weights) != len(s.worlds):
        raise ConfigError("distillation: one world weight per world")
    if s.labels not in ("true", "observed"):
        raise ConfigError(f"distillation: labels must be 'true' or 'observed', got {s.labels!r}")
    return s


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m policies.distill", description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/train/acmasac.toml", help="swarm-train config: the networks ([sac]) and run")
    ap.add_argument("--out", type=Path, default=Path("runs/distill/s1"))
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=None, help=f"DAgger rounds (default {DistillSettings.rounds})")
    ap.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="a DistillSettings field (e.g. labels=observed, grad_steps_per_round=300); with --resume it changes the saved")
    ap.add_argument("--max-minutes", type=float, default=600.0)
    ap.add_argument("--resume", action="store_true", help="go on from out/checkpoint.pt")
    ap.add_argument("--init", type=Path, metavar="SNAPSHOT", help="start the student from this snapshot's actors (a new run)")
    ap.add_argument("--teacher-only", action="store_true", help="score the teacher on world5 (seed 1, 100 episodes) and stop")
    ap.add_argument("--plot", type=Path, metavar="PNG", help="plot the run's validation scores (selection.json) to PNG and stop")
    ap.add_argument("--mark-round", type=int, help="with --plot: draw a line at this round (the shipped snapshot)")
    args = ap.parse_args(argv)
    try:
        if args.teacher_only:
            summary, _ = evaluate(FormationTeacher(), "world5", 100, VALIDATION_SEED, progress=False)
            print(json.dumps({k: summary[k] for k in ("sr", "fkr", "collisions_by_cause", "min_separation", "mean_success_length")}))
            return 0
        if args.plot:
            print(plot_selection(args.out, args.plot, args.mark_round))
            return 0
        cfg = load_train_config(args.config)
        cfg = apply_overrides(cfg, [f"run.seed={args.seed}", 'run.profile="extended"'])
        saved = load(args.out / "checkpoint.pt") if args.resume else None
        d = Distiller(cfg, _settings(args, saved["settings"] if saved else None), args.out)
        if saved:
            d.restore(saved)
            print(f"[distill] resumed at round {d.round}", flush=True)
        elif args.init:
            start = load(args.init)["learner"]
            d.learner.leader.load_state_dict(start["leader"])
            d.learner.follower.load_state_dict(start["follower"])
            print(f"[distill] student starts from {args.init}", flush=True)
        with open(args.out / "resumes.jsonl", "a") as fh:  # every session's command line, for the record
            fh.write(json.dumps({"argv": sys.argv, "round": d.round, "commit": git_commit(), "settings": asdict(d.s)}) + "\n")
        (args.out / "config.json").write_text(json.dumps(d.cfg.to_dict() | {"distill": asdict(d.s)}, indent=1, default=str))
        d.run(args.max_minutes)
        return 0
    except (ConfigError, FileNotFoundError, ValueError) as e:
        print(f"distill: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

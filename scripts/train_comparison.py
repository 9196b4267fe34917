"""Train every learned method and seed of the comparison, a few at a time, and seal each finished run.

    .venv/bin/python scripts/train_comparison.py --methods acmasac,cmasac,amasac,masac,maddpg --seeds 1,2,3 \\
        [--lanes 2] [--runs runs/compare] [--sealed results/compare/sealed] [--nice 19]

Why: the comparison is fifteen runs of one to three and a half CPU-hours each (docs/methods.md), more than a
2-core machine gives in one sitting. This keeps every core busy with one run (one thread each), resumes the
runs a stop left half done before it starts new ones, and seals each run that reached its budget
(scripts/seal_run.sh), so rerunning the same command after any interruption goes on where things stood and
does nothing twice. The runs are exactly the ones docs/methods.md lists:

    swarm-train --config configs/train/<config>.toml --out RUNS/<method>/seed<S> --seed S [--resume]

Each run's output is appended to RUNS/<method>/seed<S>.log; this prints one line per run when it starts and
ends, and every --report-every seconds each running run's updates, rate and ETA to its budget. SIGTERM (or
Ctrl-C) is passed on to the runs, which checkpoint and stop (swarm-train's own stop); the next start resumes
them. A run that fails is reported with its log's last lines and not retried; the exit status is then 1.

The queue writes its pid to RUNS/queue.pid while it runs (`kill $(cat runs/compare/queue.pid)` stops it), and a
second queue on the same RUNS is refused while the first is alive: two would train the same runs at once. --nice N
starts every run N steps nicer than the queue, so that other work on the machine keeps its share of the cores.

--threads T gives each run T threads (run.threads, set on every start and resume, so the run's config.json and
resumes.jsonl record it) and, by default, CPUs / T lanes: fewer runs at once, each sooner (docs/methods.md
measures the gain). The thread count changes only the order of floating-point sums, so a seed trained on two
threads is the same experiment, not the same bits."""

from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from policies.methods import COMPARISON_CONFIGS, LEARNED  # noqa: E402
from policies.train_config import load_train_config  # noqa: E402
from sim.config_schema import ConfigError  # noqa: E402

PROGRESS = re.compile(r"updates (\d+) \(([\d.]+)/s\)")  # swarm-train's progress line
BUDGET_REACHED = re.compile(r"budget reached \([\d.]+ min, (\d+) updates\)")


class PlanError(ValueError):
    """A method or config the plan cannot run; main prints it on one line."""


@dataclass
class Job:
    """One (method, seed) run and what its output said so far."""
    method: str
    seed: int
    folder: Path
    sealed: Path
    budget: int
    updates: int = 0
    rate: float = 0.0  # swarm-train's last reported rate (its last log period)
    first: tuple[float, int] | None = None  # (monotonic time, updates) of this launch's first progress line
    ended_at: int | None = None  # updates in swarm-train's "budget reached" line
    status: str = "waiting"  # waiting, running, sealed, stopped, failed
    log_tail: list[str] = field(default_factory=list)

    @property
    def name(self) -> str:
        return f"{self.method} seed{self.seed}"

    @property
    def started(self) -> bool:
        return (self.folder / "checkpoint.pt").exists()


def config_path(method: str) -> Path:
    return ROOT / "configs" / "train" / f"{COMPARISON_CONFIGS[method]}.toml"


def plan(methods: list[str], seeds: list[int], runs: Path, sealed: Path, budget: int | None) -> list[Job]:
    """Every (method, seed) not sealed yet: half-done runs first, then seed by seed (one of each method first)."""
    budgets = {}
    for method in methods:
        if method not in COMPARISON_CONFIGS:
            raise PlanError(f"--methods: {method!r} is not a learned method (one of {', '.join(LEARNED)})")
        try:
            budgets[method] = budget or load_train_config(config_path(method)).run.max_updates
        except ConfigError as exc:
            raise PlanError(str(exc)) from exc
    jobs = []
    for seed in seeds:
        for method in methods:
            job = Job(method, seed, runs / method / f"seed{seed}", sealed / method / f"seed{seed}", budgets[method])
            if (job.sealed / "policy").exists():
                job.status = "sealed"
            jobs.append(job)
    waiting = [j for j in jobs if j.status == "waiting"]
    return [j for j in jobs if j.status == "sealed"] + sorted(waiting, key=lambda j: not j.started)


class Queue:
    """Lanes that each take the next waiting job, run it to its end and seal it."""

    def __init__(self, jobs: list[Job], lanes: int, extra: list[str], report_every_s: float, nice: int = 0,
                 threads: int = 1) -> None:
        self.jobs, self.lanes, self.extra, self.report_every_s, self.nice = jobs, lanes, extra, report_every_s, nice
        self.threads = threads
        self.lock = threading.RLock()  # re-entrant: the SIGTERM handler runs on the main thread, which may hold it
        self.children: dict[str, subprocess.Popen] = {}
        self.stopping = False
        self.t0 = time.monotonic()

    def say(self, text: str) -> None:
        print(f"[queue {time.strftime('%H:%M:%S')}] {text}", flush=True)

    def stop(self, *_: object) -> None:
        """SIGTERM/SIGINT: no new runs; the running ones checkpoint and stop."""
        with self.lock:
            self.stopping = True
            for child in self.children.values():
                child.send_signal(signal.SIGTERM)
        self.say("stop requested: the running runs checkpoint and stop; the same command resumes them")

    def _next(self) -> Job | None:
        with self.lock:
            if self.stopping:
                return None
            for job in self.jobs:
                if job.status == "waiting":
                    job.status = "running"
                    return job
        return None

    def _command(self, job: Job) -> list[str]:
        cmd = [sys.executable, "-m", "policies.train", "--out", str(job.folder)]
        if job.started:
            cmd += ["--resume"]
        else:
            cmd += ["--config", str(config_path(job.method)), "--seed", str(job.seed)]
        # run.threads set on every start and resume, so that the run's own record (config.json, resumes.jsonl) says it
        return cmd + ["--max-updates", str(job.budget), "--set", f"run.threads={self.threads}"] + self.extra

    def _run(self, job: Job) -> None:
        job.folder.parent.mkdir(parents=True, exist_ok=True)
        cmd = self._command(job)
        threads = str(self.threads)
        env = dict(os.environ, OMP_NUM_THREADS=threads, MKL_NUM_THREADS=threads, PYTHONPATH=str(ROOT))
        with open(job.folder.parent / f"seed{job.seed}.log", "a") as log:
            log.write(f"# {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(cmd)}\n")
            with self.lock:
                if self.stopping:
                    job.status = "waiting"
                    return
                child = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
                if self.nice:
                    # After the start rather than in a preexec_fn, which is unsafe in a threaded parent; the child
                    # is still importing torch when this lands.
                    os.setpriority(os.PRIO_PROCESS, child.pid, os.getpriority(os.PRIO_PROCESS, 0) + self.nice)
                self.children[job.name] = child
            nice = (f", nice +{self.nice}" if self.nice else "") + (f", {self.threads} threads" if self.threads > 1 else "")
            self.say(f"{job.name}: {'resumed' if '--resume' in cmd else 'started'} (pid {child.pid}{nice}), budget {job.budget} updates")
            for line in child.stdout:
                log.write(line)
                log.flush()
                job.log_tail = (job.log_tail + [line.rstrip()])[-5:]
                if m := PROGRESS.search(line):
                    job.updates, job.rate = int(m.group(1)), float(m.group(2))
                    job.first = job.first or (time.monotonic(), job.updates)
                if m := BUDGET_REACHED.search(line):
                    job.ended_at = job.updates = int(m.group(1))
            rc = child.wait()
        with self.lock:
            del self.children[job.name]
        if rc != 0 and self.stopping:
            job.status = "stopped"  # stopped before swarm-train could take the signal (e.g. while importing)
            self.say(f"{job.name}: ended by the stop (exit {rc}); the same command resumes or restarts it")
        elif rc != 0:
            job.status = "failed"
            self.say(f"{job.name}: swarm-train exited {rc}; last lines:\n    " + "\n    ".join(job.log_tail))
        elif job.ended_at is not None and job.ended_at >= job.budget:
            self._seal(job)
        elif job.ended_at is not None:
            job.status = "failed"  # the wall clock (run.max_minutes) ended it short of its budget: resuming cannot help
            self.say(f"{job.name}: stopped by run.max_minutes at {job.ended_at} of {job.budget} updates; not sealed")
        else:
            job.status = "stopped"
            self.say(f"{job.name}: stopped at about {job.updates} updates; the same command resumes it")

    def _seal(self, job: Job) -> None:
        res = subprocess.run(["bash", str(ROOT / "scripts" / "seal_run.sh"), str(job.folder), str(job.sealed)],
                             cwd=ROOT, capture_output=True, text=True)
        if res.returncode != 0:
            job.status = "failed"
            self.say(f"{job.name}: sealing failed: {(res.stderr or res.stdout).strip().splitlines()[-1:]}")
            return
        job.status = "sealed"
        self.say(f"{job.name}: {job.ended_at} updates, sealed into {job.sealed}")

    def _lane(self) -> None:
        while (job := self._next()) is not None:
            self._run(job)

    def report(self) -> None:
        with self.lock:
            running = [j for j in self.jobs if j.status == "running"]
            counts = {s: sum(j.status == s for j in self.jobs) for s in ("sealed", "running", "waiting", "failed")}
        for j in running:
            self.say(f"{j.name}: {j.updates}/{j.budget} updates (now {j.rate:.1f}/s), {self._eta(j)}")
        self.say(", ".join(f"{n} {s}" for s, n in counts.items()) + f"; {(time.monotonic() - self.t0) / 3600:.2f} h so far")

    @staticmethod
    def _eta(job: Job) -> str:
        """From the mean rate since this launch's first progress line (the last period's rate swings with the load)."""
        if job.first is None or time.monotonic() - job.first[0] < 60 or job.updates <= job.first[1]:
            return "ETA not yet known"
        mean = (job.updates - job.first[1]) / (time.monotonic() - job.first[0])
        return f"mean {mean:.1f}/s since launch, ETA {(job.budget - job.updates) / mean / 3600:.1f} h"

    def run(self) -> int:
        todo = [j for j in self.jobs if j.status == "waiting"]
        self.say(f"{len(self.jobs) - len(todo)} of {len(self.jobs)} runs sealed already; {len(todo)} to train "
                 f"({sum(j.started for j in todo)} to resume) on {self.lanes} lane(s)")
        lanes = [threading.Thread(target=self._lane, daemon=True) for _ in range(self.lanes)]
        for lane in lanes:
            lane.start()
        last = time.monotonic()
        while any(lane.is_alive() for lane in lanes):
            time.sleep(0.5)
            if time.monotonic() - last >= self.report_every_s:
                self.report()
                last = time.monotonic()
        self.report()
        return 1 if any(j.status == "failed" for j in self.jobs) else 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--methods", default=",".join(LEARNED), help="comma-separated learned methods")
    ap.add_argument("--seeds", default="1,2,3", help="comma-separated training seeds")
    ap.add_argument("--lanes", type=int, help="runs at once (default: CPUs / --threads)")
    ap.add_argument("--threads", type=int, default=1, metavar="T", help="threads per run (default 1; see below)")
    ap.add_argument("--runs", type=Path, default=ROOT / "runs" / "compare", help="run folders: RUNS/<method>/seed<S>")
    ap.add_argument("--sealed", type=Path, default=ROOT / "results" / "compare" / "sealed", help="sealed runs")
    ap.add_argument("--report-every", type=float, default=300.0, metavar="S", help="progress report period (s)")
    ap.add_argument("--max-updates", type=int, help="a budget other than the configs' (a short try; such runs are "
                                                    "refused by the comparison unless it matches)")
    ap.add_argument("--nice", type=int, default=0, metavar="N", help="start each run N steps nicer than the queue (0 to 19)")
    ap.add_argument("--smoke", action="store_true", help="swarm-train's tiny runs (for tests)")
    args = ap.parse_args(argv)
    try:
        seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        print(f"train_comparison: --seeds {args.seeds!r}: expected comma-separated integers", file=sys.stderr)
        return 2
    cpus = os.cpu_count() or 1
    if not 1 <= args.threads <= cpus:
        print(f"train_comparison: --threads {args.threads}: expected 1 to {cpus} (this machine's CPUs)", file=sys.stderr)
        return 2
    if args.lanes is None:
        args.lanes = max(1, cpus // args.threads)
    if args.lanes < 1:
        print(f"train_comparison: --lanes {args.lanes}: expected at least 1", file=sys.stderr)
        return 2
    if not 0 <= args.nice <= 19:
        print(f"train_comparison: --nice {args.nice}: expected 0 to 19", file=sys.stderr)
        return 2
    budget = 40 if args.smoke and args.max_updates is None else args.max_updates  # swarm-train --smoke's own cap
    try:
        jobs = plan([m.strip() for m in args.methods.split(",")], seeds, args.runs.resolve(), args.sealed.resolve(), budget)
    except PlanError as exc:
        print(f"train_comparison: {exc}", file=sys.stderr)
        return 2
    pid_file = args.runs.resolve() / "queue.pid"
    if (other := running_queue(pid_file)) is not None:
        print(f"train_comparison: a queue is already running on {args.runs} (pid {other}, {pid_file}); "
              f"stop it first (kill {other})", file=sys.stderr)
        return 2
    queue = Queue(jobs, args.lanes, ["--smoke"] if args.smoke else [], args.report_every, args.nice, args.threads)
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, queue.stop)
    pid_file.parent.mkdir(parents=True, exist_ok=True)
    pid_file.write_text(f"{os.getpid()}\n")
    try:
        return queue.run()
    finally:
        pid_file.unlink(missing_ok=True)


def running_queue(pid_file: Path) -> int | None:
    """The pid in pid_file when that process is alive and is a comparison queue (a stale file names a dead or
    reused pid), else None."""
    try:
        pid = int(pid_file.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return None
    except PermissionError:
        pass  # alive, another user's
    cmdline = Path(f"/proc/{pid}/cmdline")
    if cmdline.exists() and b"train_comparison" not in cmdline.read_bytes():
        return None  # the pid was reused by something else
    return pid


if __name__ == "__main__":
    sys.exit(main())

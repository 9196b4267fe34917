"""`swarm-sitl`: fly an exported policy through the whole onboard stack against the emulator, and score it.

    swarm-sitl --world world5 --policy policies/pretrained/acmasac --episodes 5 --speed 5 --out runs/sitl [--seed 0]

Per episode (one emulator process per episode, spawned from the episode seed swarm-eval flies for the same
--seed, so both evaluate the very same episodes): start the emulator, one swarm-agent process per vehicle (Zenoh
peers on 127.0.0.1 TCP, multicast scouting off, connected through the launcher's hub session; TLS when
--zenoh-config sets certificates), wait until every agent is READY (a follower only once it heard its leader; the
wait reports who has not), publish the mission, follow the emulator's ground-truth log to the episode's end (or a timeout),
end the mission (agents hold), stop every child, score the log with sim.metrics.score_trajectory and draw it.
Writes OUT/summary.json (swarm-eval's keys via sim.metrics.summarize, plus per-episode records) and
OUT/episodes/NNN_seed*/trajectory.png. Every bus sample is signed: with --keys DIR every episode flies as that roster's
swarm, otherwise each episode gets a key directory of its own, made in a private temporary folder and removed with
it (so no episode's samples verify in another). The policy folder is checked whole (manifest digest, files, graphs)
before anything starts. Exits 0 when every episode ran, 1 when one could not, 130 on Ctrl-C, with
no child process left and no port left bound in every case."""

from __future__ import annotations

import argparse
import functools
import json
import math
import signal
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from sim.config_schema import EMULATOR_SCHEMA, cli_type
from sim.metrics import EpisodeRecord, summarize
from sim.policy_manifest import ManifestError
from sim.policy_runtime import OnnxSwarmPolicy
from sim.seeds import eval_episode_seeds
from sim.worlds import ConfigError, load_world
from swarm_bridge.auth import BusAuth
from swarm_bridge.safety import SafetyParams, add_filter_flags, filter_from_flags, safety_toml
from swarm_bridge.bus import BusConfigError, zenoh_config
from swarm_bridge.keys import GROUND_ID, KeyDirError, Roster, load_roster, make_key_dir
from swarm_bridge.payload import Mission
from swarm_bridge.ports import free_tcp_port
from swarm_bridge.sitl.ground_station import GroundStation
from swarm_bridge.sitl.procs import Child, ChildGroup
from swarm_bridge.sitl.truthlog import TruthLog

PY = sys.executable
MISSION_REPEAT_S = 0.5  # wall: the mission is re-published so a late subscriber still hears it


READY_REPORT_S = 10.0  # wall: how often a slow start says who it is waiting for


def waiting_for(statuses: dict[int, dict], ids: list[int]) -> str:
    """Who is not READY yet, and why: 'uav 3 wait_leader (no sample from leader 1 yet), uav 4 no status yet'."""
    out = []
    for i in ids:
        s = statuses.get(i)
        if s is None:
            out.append(f"uav {i} no status yet")
        elif s.get("state") != "ready":
            heard = "" if s.get("leader_heard") in (None, True) else ", has not heard its leader"
            out.append(f"uav {i} {s.get('state')}{f' ({r})' if (r := s.get('reason')) else ''}{heard}")
    return ", ".join(out) or "nobody"


def link_protocol(config_file: Path | None) -> str:
    """'tls' when the Zenoh config gives this side a listening certificate, else 'tcp'."""
    if config_file is None:
        return "tcp"
    cert = json.loads(zenoh_config(config_file=config_file).get_json("transport/link/tls/listen_certificate"))
    return "tls" if cert else "tcp"


# (decision) the share of an episode's wall time the emulator may drop before its timing no longer counts as the
# flight stack's: it re-anchors its clock only when it falls 0.25 s behind (sim.emulator.emulator.SLIP_AFTER_S), so a
# healthy run drops none, while a starved one (two trainings on a 2-core machine at --speed 3) dropped 40-80%
SLIP_LIMIT_SHARE = 0.01
# (decision) the share of an episode's setpoints that may reach the vehicle late (sim.emulator.setpoint_age: older
# than half a control period) before the agents no longer count as keeping up. The emulator can keep its clock
# while the agents starve: on a 2-core machine losing a third of its CPU to the hypervisor, --speed 2 kept the
# emulator's clock and still cost vehicle collisions with the filter on, which --speed 1 on the same machine flew
# without (docs/emulator.md, "Keeping up")
SETPOINT_LATE_LIMIT_SHARE = 0.02


def emulator_timing(log_path: Path, speed: float) -> dict[str, float] | None:
    """The emulator's own account of its clock, from the "stopped" line it writes at exit: emulated seconds, wall
    seconds it dropped because it fell behind (`slipped_s`) and their share of its wall time, and how late the
    agents' setpoints reached it (`setpoint_late_share`, `setpoint_age_p99_ms`; sim.emulator.setpoint_age). None
    without one."""
    try:
        lines = log_path.read_text(errors="replace").splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        if line.startswith("{") and '"stopped"' in line:
            try:
                ev = json.loads(line)
                emulated, slipped = float(ev["emulated_s"]), float(ev["slipped_s"])
            except (ValueError, KeyError, TypeError):
                return None
            wall = emulated / speed + slipped
            out = {"emulated_s": emulated, "slipped_s": slipped, "slip_share": slipped / wall if wall > 0 else 0.0}
            age = ev.get("setpoint_age")
            if isinstance(age, dict) and age.get("count"):
                out["setpoint_late_share"] = float(age["late_share"])
                out["setpoint_age_p99_ms"] = age.get("p99_ms")
            return out
    return None


class EpisodeError(RuntimeError):
    """An episode that could not be flown (a child died, nobody got ready); the message says what and where."""


@dataclass
class SitlOptions:
    world: str
    policy: str
    episodes: int
    speed: float
    out: Path
    seed: int = 0
    # the emulated vehicles
    flavour: str = "px4"  # the autopilot the emulator speaks as: "px4" or "ardupilot"
    telemetry_hz: float = 20.0  # the emulator's fast-stream rate (>= the 10 Hz control tick)
    episode_steps: int | None = None  # None: the world's
    altitude_base: float = 20.0  # vehicle i flies at altitude_base + altitude_step * i metres
    altitude_step: float = 2.0
    # the agents
    setpoint: str = "velocity"  # the setpoint kind the agents send: "velocity" or "acceleration"
    ready_timeout_s: float = 90.0  # how long every agent may take to report ready before the episode fails
    leader_lost_s: float = 1.0  # the agents' leader-lost bound, s of vehicle time
    stale_s: float = 0.5  # the agents' teammate staleness bound, s of vehicle time
    # the run
    plots: bool = True
    quiet: bool = False
    start: str = "spawn"  # "spawn": flying start at the spawn state, as the simulator; "hover": from take-off hover
    keys: Path | None = None  # a swarm-keys directory; None: a fresh one per episode
    zenoh_config: Path | None = None  # Zenoh JSON5 config for the hub and every agent (TLS, access control)
    airframe: str = "unicycle"  # emulator --airframe: the unicycle is the kinematics the policy was trained on
    dynamics: tuple[str, ...] = ()  # further emulator flags: --velocity-tau, --wind-* (see emulator_dynamics_argv)
    safety: str = "on"  # the agents' separation filter (swarm-agent --safety)
    safety_params: SafetyParams = field(default_factory=SafetyParams)  # its settings, given to every agent
    hosts: str = "local"  # "netns": every vehicle and the ground station on a host (namespace) of its own
    net_config: Path | None = None  # the --hosts netns TOML (swarm_bridge.sitl.netsitl.NetConfig)
    tracking_tau: float = 0.0  # s: the agents' velocity-lag compensation (swarm-agent --tracking-tau); 0: none


@dataclass
class EpisodeResult:
    index: int
    seed: int
    record: EpisodeRecord | None
    wall_s: float
    error: str | None = None
    agents_held: bool = False
    agent_failsafes: list[str] = field(default_factory=list)
    start_speeds: list[float] = field(default_factory=list)
    safety: dict[str, int] = field(default_factory=dict)  # the agents' filter counts, summed: ticks, interventions, infeasible
    agent_states: dict[str, dict] = field(default_factory=dict)  # each agent's last status, abridged
    timing: dict[str, float] | None = None  # the emulator's clock (emulator_timing)
    extra: dict[str, Any] = field(default_factory=dict)  # what a subclass adds (swarm_bridge.sitl.netsitl)

    def to_dict(self) -> dict[str, Any]:
        d = {"index": self.index, "seed": self.seed, "wall_s": round(self.wall_s, 2), "error": self.error,
             "agents_held": self.agents_held, "agent_failsafes": self.agent_failsafes,
             "start_speeds": [round(v, 2) for v in self.start_speeds], "safety": self.safety,
             "agent_states": self.agent_states, "timing": self.timing, **self.extra}
        if self.record is not None:
            d.update(self.record.to_dict())
        return d


class SitlRun:
    """One swarm-sitl invocation: the hub session, the children, the episodes."""

    def __init__(self, opts: SitlOptions):
        self.o = opts
        self.world = load_world(opts.world)
        self.manifest = OnnxSwarmPolicy(opts.policy).manifest  # the whole folder: digest, files and graphs
        if self.world.followers > self.manifest.max_followers:
            raise ManifestError(f"{opts.policy}: the policy takes at most {self.manifest.max_followers} followers, "
                                f"{self.world.name} has {self.world.followers}")
        self.children = ChildGroup()
        self.ports: dict[str, list[int]] = {"zenoh_tcp": [], "mavlink_udp": []}
        self.proto = link_protocol(opts.zenoh_config)
        self.hub = f"{self.proto}/127.0.0.1:{free_tcp_port()}"
        self.ports["zenoh_tcp"].append(int(self.hub.rsplit(":", 1)[1]))
        self.gs: GroundStation | None = None
        self.roster: Roster | None = None
        if opts.keys is not None:
            self.roster = load_roster(opts.keys)
            n = 1 + self.world.followers
            missing = [i for i in range(1, n + 1) if i not in self.roster.members]
            if missing:
                raise KeyDirError(f"{opts.keys}: the roster of swarm {self.roster.swarm!r} has no vehicle "
                                  f"{missing[0]} ({self.world.name} flies {n})")
            BusAuth.from_key_dir(opts.keys, GROUND_ID)  # the ground station's own key must be there and match
        self._key_tmp: tempfile.TemporaryDirectory | None = None

    def say(self, text: str) -> None:
        if not self.o.quiet:
            print(f"[swarm-sitl] {text}", flush=True)

    # ---- one episode ------------------------------------------------------------------------------------------
    def _start_emulator(self, ep_dir: Path, seed: int) -> tuple[Child, dict, TruthLog]:
        o = self.o
        truth = ep_dir / "truth.jsonl"
        argv = [PY, "-m", "sim.emulator.cli", "--world", o.world, "--seed", str(seed), "--speed", str(o.speed),
                "--flavour", o.flavour, "--bind-base", "0", "--send-base", "-1", "--telemetry-hz", str(o.telemetry_hz),
                "--altitude-base", str(o.altitude_base), "--altitude-step", str(o.altitude_step),
                "--truth-log", str(truth)]
        if o.episode_steps is not None:
            argv += ["--episode-steps", str(o.episode_steps)]
        if o.start == "spawn":
            argv += ["--start-at-spawn-state"]
        argv += ["--airframe", o.airframe, *o.dynamics]
        emu = self.children.start("emulator", self._emulator_argv(argv), ep_dir / "emulator.log", stdout_pipe=True)
        info = emu.wait_ready(60.0)
        if info is not None:
            self.ports["mavlink_udp"] += [v["bind_port"] for v in info["vehicles"]]
            return emu, info, TruthLog(truth)
        raise EpisodeError(f"emulator did not become ready: {emu.log_tail()}")

    def _episode_keys(self, index: int, swarm: str, vehicles: int) -> Path:
        """The key directory of one episode: the given one, or a fresh one in the run's private temporary folder."""
        if self.o.keys is not None:
            return self.o.keys
        if self._key_tmp is None:
            self._key_tmp = tempfile.TemporaryDirectory(prefix="swarm-sitl-keys-")  # 0700: private keys inside
        path = Path(self._key_tmp.name) / f"episode{index}"
        make_key_dir(path, swarm, vehicles, force=True)
        return path

    def _start_agents(self, ep_dir: Path, info: dict, swarm: str, keys: Path) -> list[Child]:
        o = self.o
        agents = []
        n = len(info["vehicles"])
        roster = load_roster(keys)
        for i, v in enumerate(info["vehicles"]):
            member = roster.members.get(v["sysid"])
            if member is None or member.role != v["role"]:
                raise EpisodeError(f"{keys}: vehicle {v['sysid']} is the emulator's {v['role']}, the roster says "
                                   f"{member.role if member else 'nothing'}")
            argv = [PY, "-m", "swarm_bridge.cli", "--id", str(v["sysid"]), "--role", v["role"],
                    "--connect", f"udpout:127.0.0.1:{v['bind_port']}", "--policy", o.policy, "--swarm", swarm,
                    *self._agent_bus_argv(v), "--keys", str(keys),
                    "--altitude", str(v["altitude"]), "--setpoint", o.setpoint, "--swarm-size", str(n),
                    "--stale-s", str(o.stale_s), "--leader-lost-s", str(o.leader_lost_s), "--safety", o.safety,
                    "--tracking-tau", repr(o.tracking_tau)]
            if o.safety_params != SafetyParams():  # non-default filter settings reach every agent as its [safety]
                argv += ["--config", str(self._safety_config_file)]
            agents.append(self.children.start(f"agent{v['sysid']}", self._agent_argv(v, argv),
                                              ep_dir / f"agent{v['sysid']}.log"))
        return agents

    @functools.cached_property
    def _safety_config_file(self) -> Path:
        """The agents' config file carrying --safety-config's settings, written once per run into its folder (over any
        file an earlier run left there)."""
        path = self.o.out / "agent_safety.toml"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(safety_toml(self.o.safety_params))
        return path

    # ---- where the processes run (swarm_bridge.sitl.netsitl overrides these for --hosts netns) --------------
    def _emulator_argv(self, argv: list[str]) -> list[str]:
        return argv

    def _agent_bus_argv(self, v: dict) -> list[str]:
        """The agent's Zenoh flags: a peer on its own loopback port, connected to the launcher's hub."""
        port = free_tcp_port()
        self.ports["zenoh_tcp"].append(port)
        argv = ["--zenoh-listen", f"{self.proto}/127.0.0.1:{port}", "--zenoh-connect", self.hub]
        if self.o.zenoh_config is not None:
            argv += ["--zenoh-config", str(self.o.zenoh_config)]
        return argv

    def _agent_argv(self, v: dict, argv: list[str]) -> list[str]:
        return argv

    def _open_ground_station(self) -> GroundStation:
        return GroundStation("sitl", listen=[self.hub], config_file=self.o.zenoh_config)

    def _episode_extra(self, index: int) -> dict[str, Any]:
        return {}

    def _summary_extra(self) -> dict[str, Any]:
        return {}

    def _flight_event(self, event: str, index: int, truth: TruthLog) -> None:
        """Called with 'mission' (just published), 'step' (every poll of the flight loop) and 'end' (the agents were
        told the mission ended, before they stop); the local launcher has nothing to do."""

    def _check_alive(self, emu: Child, agents: list[Child]) -> None:
        for c in [emu, *agents]:
            if not c.alive():
                raise EpisodeError(f"{c.name} exited with code {c.proc.returncode}:\n{c.log_tail()}")

    def run_episode(self, index: int, seed: int) -> EpisodeResult:
        o = self.o
        t0 = time.monotonic()
        ep_dir = o.out / "episodes" / f"{index:03d}_seed{seed}"
        ep_dir.mkdir(parents=True, exist_ok=True)
        swarm = self.swarm_name(index, seed)
        ids: list[int] = []
        emu: Child | None = None
        try:
            emu, info, truth = self._start_emulator(ep_dir, seed)
            keys = self._episode_keys(index, swarm, len(info["vehicles"]))
            self.gs.use_swarm(swarm, BusAuth.from_key_dir(keys, GROUND_ID))
            agents = self._start_agents(ep_dir, info, swarm, keys)
            ids = [v["sysid"] for v in info["vehicles"]]
            statuses = self.gs.status
            deadline = time.monotonic() + o.ready_timeout_s
            next_report = time.monotonic() + READY_REPORT_S
            while not all(statuses.get(i, {}).get("state") == "ready" for i in ids):
                self._check_alive(emu, agents)
                failed = [s for i in ids if (s := statuses.get(i, {})).get("state") == "failed"]
                if failed:
                    raise EpisodeError(f"agent {failed[0]['id']} failed: {failed[0].get('reason')}")
                if time.monotonic() > deadline:
                    raise EpisodeError(f"agents not READY after {o.ready_timeout_s:.0f} s: {waiting_for(statuses, ids)}")
                if time.monotonic() >= next_report:
                    self.say(f"episode {index}: waiting for {waiting_for(statuses, ids)}")
                    next_report = time.monotonic() + READY_REPORT_S
                time.sleep(0.05)
            goal = tuple(info["goal"])
            mission_seq = 1
            self.gs.publish(Mission(mission_seq, "active", goal))
            self._flight_event("mission", index, truth)
            steps_limit = info["episode_steps"]
            # wall budget: the whole episode at the emulator's speed, three times over, plus start-up slack
            episode_deadline = time.monotonic() + 3.0 * steps_limit * info["dt"] / o.speed + 30.0
            next_repeat = time.monotonic() + MISSION_REPEAT_S
            while True:
                truth.poll()
                if truth.finished:
                    break
                self._check_alive(emu, agents)
                self._flight_event("step", index, truth)
                now = time.monotonic()
                if now > episode_deadline:
                    self.say(f"episode {index}: no episode end within the wall budget; scoring what the log holds")
                    break
                if now >= next_repeat:
                    self.gs.publish(Mission(mission_seq, "active", goal))
                    next_repeat = now + MISSION_REPEAT_S
                time.sleep(0.02)
            start_speeds = [v["v"] for v in truth.steps[0]["vehicles"]] if truth.steps else []
            self.gs.publish(Mission(mission_seq + 1, "end", goal))
            held_deadline = time.monotonic() + 5.0
            next_repeat = time.monotonic() + MISSION_REPEAT_S
            while time.monotonic() < held_deadline and not all(
                    statuses.get(i, {}).get("state") in ("holding", "landing") for i in ids):
                if time.monotonic() >= next_repeat:  # on a lossy link one "end" may not arrive
                    self.gs.publish(Mission(mission_seq + 1, "end", goal))
                    next_repeat = time.monotonic() + MISSION_REPEAT_S
                time.sleep(0.05)
            self._flight_event("end", index, truth)
            held = all(statuses.get(i, {}).get("state") in ("holding", "landing") for i in ids)
            failsafes = sorted({f"{i}: {s.get('reason')}" for i in ids if (s := statuses.get(i, {})).get("reason")
                                and s.get("reason") not in ("mission ended",) and s.get("state") == "holding"})
            safety = {k: sum(int(statuses.get(i, {}).get("safety", {}).get(k, 0)) for i in ids)
                      for k in ("ticks", "interventions", "infeasible")}
            agent_states = {str(i): {k: statuses.get(i, {}).get(k) for k in ("state", "reason", "t_ms", "policy_ticks",
                                                                              "ticks_skipped", "masked", "leader_heard")}
                            for i in ids}
            self.children.stop(agents)
            timing = self._stop_emulator(emu)
            truth.poll()
            if not truth.steps:  # say what the agents were doing: the clock starts once all fly setpoints at once
                states = ", ".join(f"uav {i} {a['state']}{f' ({r})' if (r := a.get('reason')) else ''}"
                                   for i, a in agent_states.items())
                raise EpisodeError(f"the episode never started (no step in the truth log); the agents: {states}")
            record = truth.score(seed=seed, world=self.world)
            if o.plots:
                self._plot(truth, record, ep_dir)
            return EpisodeResult(index, seed, record, time.monotonic() - t0, agents_held=held,
                                 agent_failsafes=failsafes, start_speeds=start_speeds, safety=safety,
                                 agent_states=agent_states, timing=timing, extra=self._episode_extra(index))
        except EpisodeError as exc:
            # a failed episode keeps the emulator's clock account too: a starved machine is a common reason to fail
            timing = self._stop_emulator(emu) if emu is not None else None
            return EpisodeResult(index, seed, None, time.monotonic() - t0, error=str(exc), timing=timing,
                                 extra=self._episode_extra(index))
        finally:
            self.children.stop()

    def _stop_emulator(self, emu: Child) -> dict[str, float] | None:
        """Stop the episode's emulator as Ctrl-C would (it then writes its clock account) and read that account."""
        self.children.stop([emu], sig=signal.SIGINT)
        return emulator_timing(emu.log_path, self.o.speed) if emu.log_path is not None else None

    def _plot(self, truth: TruthLog, record: EpisodeRecord, ep_dir: Path) -> None:
        try:
            from sim.plotting import plot_episode
        except ImportError as exc:  # matplotlib is not part of the onboard install
            self.say(f"no trajectory PNG ({exc}); install the [sitl] extra for plots")
            return
        plot_episode(truth.trajectory(record, self.world.name), ep_dir / "trajectory.png",
                     title=f"SITL {self.world.name} seed {record.seed}: {record.outcome_name} after {record.length} steps")

    # ---- the run ----------------------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        o = self.o
        o.out.mkdir(parents=True, exist_ok=True)
        seeds = eval_episode_seeds(o.seed, o.episodes)
        # one hub for the run; each episode has its own swarm name (and, unless --keys, its own keys)
        self.gs = self._open_ground_station()
        self.say(f"{self.world.name}: {len(seeds)} episode(s) at speed {o.speed:g}, Zenoh hub {self.hub}, out {o.out}")
        results: list[EpisodeResult] = []
        t0 = time.monotonic()
        try:
            for k, seed in enumerate(seeds):
                res = self.run_episode(k, seed)
                results.append(res)
                elapsed = time.monotonic() - t0
                eta = elapsed / (k + 1) * (len(seeds) - k - 1)
                if res.record is not None:
                    r = res.record
                    self.say(f"{self.world.name} episode {k + 1}/{len(seeds)} seed {seed}: {r.outcome_name} after "
                             f"{r.length} steps, FKR {r.fkr:.2f} ({res.wall_s:.1f} s wall); ETA {eta:.0f} s")
                else:
                    self.say(f"{self.world.name} episode {k + 1}/{len(seeds)} seed {seed}: ERROR {res.error}; "
                             f"ETA {eta:.0f} s")
        finally:
            self.children.stop()
            self.gs.close()
            if self._key_tmp is not None:
                self._key_tmp.cleanup()
        doc = self._summary(results, time.monotonic() - t0)
        t = doc["timing"]
        if t["episodes_behind"]:  # said even with --quiet: the figures above do not describe the flight stack
            print(f"swarm-sitl: warning: this machine fell behind --speed {o.speed:g} in {len(t['episodes_behind'])} "
                  f"of {len(results)} episode(s) (the emulator dropped up to {t['max_slip_share']:.0%} of its wall "
                  "time), so the agents did not fly on the flight stack's timing; rerun with a lower --speed or on a "
                  "quieter machine", file=sys.stderr, flush=True)
        if t["episodes_agents_late"]:
            print(f"swarm-sitl: warning: the agents answered late in {len(t['episodes_agents_late'])} of {len(results)} "
                  f"episode(s) (up to {t['max_setpoint_late_share']:.0%} of the setpoints reached the vehicle more than "
                  "half a control period after the state they answer), so the vehicles flew stale actions the "
                  "simulator never does; rerun with a lower --speed or on a quieter machine", file=sys.stderr, flush=True)
        if t["episodes_unmeasured"]:
            print(f"swarm-sitl: warning: no clock account from the emulator for {len(t['episodes_unmeasured'])} of "
                  f"{len(results)} episode(s) (it never started, or did not stop cleanly): their timing is unknown",
                  file=sys.stderr, flush=True)
        return doc

    def swarm_name(self, index: int, seed: int) -> str:
        return self.roster.swarm if self.roster is not None else f"sitl-{index}-{seed}"

    def _summary(self, results: list[EpisodeResult], wall_s: float) -> dict[str, Any]:
        o = self.o
        records = [r.record for r in results if r.record is not None]
        doc: dict[str, Any] = summarize(records) if records else {"episodes": 0}
        counts = {k: sum(r.safety.get(k, 0) for r in results) for k in ("ticks", "interventions", "infeasible")}
        doc["safety"] = {"enabled": o.safety == "on", **counts, "params": asdict(o.safety_params),
                         "intervention_rate": counts["interventions"] / counts["ticks"] if counts["ticks"] else 0.0}
        timed = [r for r in results if r.timing is not None]
        shares = [r.timing["slip_share"] for r in timed]
        late = [r.index for r in timed if r.timing["slip_share"] > SLIP_LIMIT_SHARE]
        sp_shares = [r.timing.get("setpoint_late_share", 0.0) for r in timed]
        agents_late = [r.index for r, s in zip(timed, sp_shares) if s > SETPOINT_LATE_LIMIT_SHARE]
        unmeasured = [r.index for r in results if r.timing is None]
        # ok only when every episode, failed ones included, has the emulator's account, none fell behind and in none
        # did the agents answer late
        doc["timing"] = {"slip_limit_share": SLIP_LIMIT_SHARE, "max_slip_share": max(shares, default=None),
                         "setpoint_late_limit_share": SETPOINT_LATE_LIMIT_SHARE,
                         "max_setpoint_late_share": max(sp_shares, default=None),
                         "episodes_measured": len(shares), "episodes_unmeasured": unmeasured, "episodes_behind": late,
                         "episodes_agents_late": agents_late,
                         "ok": bool(shares) and not late and not agents_late and not unmeasured}
        doc.update({"world": self.world.name, "seed": o.seed, "policy": str(o.policy), "profile": self.manifest.profile,
                    "speed": o.speed, "flavour": o.flavour, "setpoint": o.setpoint, "tracking_tau": o.tracking_tau, "mode": "sitl",
                    "airframe": o.airframe, "dynamics": list(o.dynamics),
                    "episode_steps": o.episode_steps, "wall_s": round(wall_s, 2),
                    "errors": [{"index": r.index, "seed": r.seed, "error": r.error} for r in results if r.error],
                    "records": [r.to_dict() for r in results], "children": self.children.pids, "ports": self.ports,
                    "bus": {"signed": True, "keys": str(o.keys) if o.keys else "a fresh key directory per episode",
                            "zenoh_config": str(o.zenoh_config) if o.zenoh_config else None, "transport": self.proto,
                            "ground_station": self.gs.counters() if self.gs is not None else None}})
        doc.update(self._summary_extra())
        path = o.out / "summary.json"
        path.write_text(json.dumps(doc, indent=2))
        if records and o.plots:
            try:
                from sim.plotting import plot_metrics
                plot_metrics({self.world.name: doc}, o.out / "metrics.png", title=f"SITL {o.policy}")
            except ImportError:
                pass
        return doc


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="swarm-sitl", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--world", default="world5", help="world name (configs/worlds) or TOML path")
    p.add_argument("--policy", required=True, help="exported policy folder")
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--speed", type=cli_type(EMULATOR_SCHEMA["speed"]), default=5.0, help="emulated seconds per wall second")
    p.add_argument("--out", default="runs/sitl", help="output folder (summary.json, episodes/*/trajectory.png)")
    p.add_argument("--seed", type=int, default=0, help="evaluation seed: the same episodes as swarm-eval --seed")
    p.add_argument("--start", choices=("spawn", "hover"), default="spawn",
                   help="episode start: 'spawn' = flying start at the world's spawn state, speed included, as the simulator "
                        "starts (default); 'hover' = from where take-off left each vehicle, at v_min")
    v = p.add_argument_group("the emulated vehicles (swarm-emulator; docs/emulator.md)")
    v.add_argument("--flavour", choices=("px4", "ardupilot"), default="px4", help="the autopilot the emulator speaks as")
    v.add_argument("--telemetry-hz", type=float, default=20.0, help="emulator fast-stream rate (>= the 10 Hz tick)")
    v.add_argument("--episode-steps", type=int, default=None, help="cap the episode length (default: the world's)")
    v.add_argument("--altitude-base", type=float, default=20.0, metavar="BASE",
                   help="vehicle i flies at BASE + STEP * i metres (default 20)")
    v.add_argument("--altitude-step", type=float, default=2.0, metavar="STEP", help="see --altitude-base (default 2)")
    v.add_argument("--airframe", choices=("unicycle", "multirotor"), default="unicycle",
                   help="unicycle: the paper's kinematics the policy was trained on (default); multirotor: velocity lag, "
                        "tilt limits, wind")
    for flag, help_text in PASSED_DYNAMICS:
        v.add_argument(flag, type=float, default=None, help=f"{help_text} (default: the emulator's)")
    g = p.add_argument_group("the agents (swarm-agent; docs/safety.md, docs/security.md)")
    g.add_argument("--setpoint", choices=("velocity", "acceleration"), default="velocity",
                   help="the setpoint kind the agents send")
    add_filter_flags(g, "on", "every agent, between the policy and the setpoints")
    g.add_argument("--leader-lost-s", type=float, default=1.0, help="agents' leader-lost bound (vehicle time)")
    g.add_argument("--stale-s", type=float, default=0.5, help="agents' teammate staleness bound (vehicle time)")
    g.add_argument("--tracking-tau", type=float, default=0.0, metavar="S",
                   help="the agents compensate a velocity loop of this time constant, s (swarm-agent --tracking-tau; "
                        "default 0: none); set it to the airframe's --velocity-tau to cancel the lag")
    g.add_argument("--keys", default=None, metavar="DIR",
                   help="swarm key directory (swarm-keys) to sign the bus with; default: a fresh one per episode")
    g.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="Zenoh JSON5 config for the hub and every agent (TLS certificates switch the endpoints to tls/)")
    h = p.add_argument_group("a swarm across hosts (docs/network.md)")
    h.add_argument("--hosts", choices=("local", "netns"), default="local",
                   help="local: every process on this host's loopback (default); netns: each vehicle and the ground "
                        "station in a network namespace of its own, joined through a Zenoh router (root only)")
    h.add_argument("--net-config", default=None, metavar="TOML",
                   help="with --hosts netns: router layout, agent mode, and each link's loss, delay, jitter, reordering")
    p.add_argument("--no-plots", action="store_true", help="skip the PNGs")
    p.add_argument("--quiet", action="store_true")
    return p


# The emulator's dynamics flags swarm-sitl passes on when given (float values; the emulator's defaults otherwise).
PASSED_DYNAMICS: tuple[tuple[str, str], ...] = (
    ("--velocity-tau", "multirotor velocity time constant, s"),
    ("--wind-speed", "steady wind, m/s (both airframes)"),
    ("--wind-from", "compass direction the wind blows from, degrees"),
    ("--wind-gust", "gust standard deviation per axis, m/s"),
)


def emulator_dynamics_argv(a: argparse.Namespace) -> tuple[str, ...]:
    """The emulator flags for the dynamics options that were given, range-checked here by the emulator's own rules
    (ValueError) so that a bad value stops the run before any episode starts."""
    from sim.emulator.airframes import AirframeConfig
    from sim.emulator.wind import WindConfig

    AirframeConfig(a.airframe, 0.5 if a.velocity_tau is None else a.velocity_tau,
                   wind=WindConfig(a.wind_speed or 0.0, a.wind_from or 0.0, a.wind_gust or 0.0)).validate()
    given = ((flag, getattr(a, flag[2:].replace("-", "_"))) for flag, _ in PASSED_DYNAMICS)
    return tuple(x for flag, value in given if value is not None for x in (flag, repr(float(value))))


def _raise_interrupt(signum, frame):  # SIGTERM takes the same clean path as Ctrl-C
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    if a.episodes < 1:
        print("swarm-sitl: --episodes must be >= 1", file=sys.stderr)
        return 2
    opts = SitlOptions(world=a.world, policy=a.policy, episodes=a.episodes, speed=a.speed, out=Path(a.out), seed=a.seed,
                       flavour=a.flavour, setpoint=a.setpoint, telemetry_hz=a.telemetry_hz,
                       episode_steps=a.episode_steps, altitude_base=a.altitude_base, altitude_step=a.altitude_step,
                       leader_lost_s=a.leader_lost_s, stale_s=a.stale_s, plots=not a.no_plots, quiet=a.quiet, start=a.start,
                       airframe=a.airframe, safety=a.safety, tracking_tau=a.tracking_tau)
    if not (math.isfinite(a.tracking_tau) and 0.0 <= a.tracking_tau <= 5.0):
        print(f"swarm-sitl: --tracking-tau must be in [0, 5] s, got {a.tracking_tau}", file=sys.stderr)
        return 2
    try:
        opts.safety_params = filter_from_flags(a) or SafetyParams()
        opts.dynamics = emulator_dynamics_argv(a)
        opts.keys = Path(a.keys) if a.keys else None
        opts.zenoh_config = Path(a.zenoh_config) if a.zenoh_config else None
        opts.hosts, opts.net_config = a.hosts, Path(a.net_config) if a.net_config else None
        if a.hosts == "netns":  # docs/network.md
            from swarm_bridge.sitl.netsitl import NetSitlRun
            run = NetSitlRun(opts)
        elif a.net_config:
            raise ValueError("--net-config needs --hosts netns")
        else:
            run = SitlRun(opts)
    except (ConfigError, ManifestError, KeyDirError, BusConfigError, ValueError, OSError, RuntimeError) as exc:
        print(f"swarm-sitl: {exc}", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        doc = run.run()
    except KeyboardInterrupt:
        run.children.stop()
        print("swarm-sitl: interrupted; every child stopped", file=sys.stderr)
        return 130
    line = {k: doc.get(k) for k in ("world", "episodes", "sr", "fkr", "smt", "mean_success_length")}
    line["min_separation_min"] = (doc.get("min_separation") or {}).get("min")
    line["intervention_rate"] = doc["safety"]["intervention_rate"]
    line["timing_ok"] = doc["timing"]["ok"]
    print(json.dumps(line), flush=True)
    return 1 if doc["errors"] or not doc.get("episodes") else 0


if __name__ == "__main__":
    sys.exit(main())

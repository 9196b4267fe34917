"""The spoofed-leader attack replayed against swarm-sitl's real processes (emulator, one swarm-agent per vehicle, the
launcher's ground station as the Zenoh hub on 127.0.0.1): a stranger publishing plausible leader samples at 50 Hz,
as id 99 and as the real leader's id 1 with a huge counter, unsigned and signed with keys the roster does not know,
leaves the follower's distance to its real leader within 5 m of the same episode flown without it, over 15 s. Every
forged sample is refused and counted, and the follower says so in its own status."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from sim.seeds import eval_episode_seeds
from swarm_bridge.auth import ENVELOPE, SIG_LEN, Signer
from swarm_bridge.bus import obs_key, status_key, zenoh_config
from swarm_bridge.payload import ObsSample, decode_status, encode_obs

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "policies" / "pretrained" / "acmasac"
STEPS = 150  # 15 s of episode
# Two flights of one SITL episode differ by timing alone (a setpoint a physics tick later here or there): at speed 2,
# in separate processes, that stays around a metre over 15 s on this episode; faster, a loaded machine shows it more.
CMD = [sys.executable, "-m", "swarm_bridge.sitl.launcher", "--world", "world1", "--policy", str(SHIPPED), "--episodes", "1",
       "--episode-steps", str(STEPS), "--speed", "2", "--seed", "0", "--no-plots", "--leader-lost-s", "5", "--stale-s", "2"]


class Spoofer(threading.Thread):
    """A stranger on the bus: its own Zenoh session on the hub, putting forged leader samples at 50 Hz (wall), and
    listening to the follower's (signed, but readable) status."""

    def __init__(self, hub: str, swarm: str):
        super().__init__(daemon=True)
        self.session = zenoh.open(zenoh_config(connect=[hub]))
        self.swarm = swarm
        self.stop = threading.Event()
        self.sent = 0
        self.follower_status: dict = {}
        self.as_99 = Signer(99, Ed25519PrivateKey.generate())  # not in the roster
        self.as_1 = Signer(1, Ed25519PrivateKey.generate())  # the real leader's id, not its key
        self.as_1._counter = 10**18  # and a huge counter, which used to win the ordering
        self._sub = self.session.declare_subscriber(status_key(swarm, 2), self._on_status)

    def _on_status(self, sample) -> None:
        data = sample.payload.to_bytes()
        self.follower_status = decode_status(data[ENVELOPE.size:-SIG_LEN])

    def run(self) -> None:
        seq = 10**6
        while not self.stop.is_set():
            seq += 1
            # a leader far outside the airspace, where the unsigned attack dragged the follower
            z = np.array([900.0, 900.0, 15.0, 0.0, 500.0, 480.0, 0.0, 60.0, 0.0], np.float32)
            for uid, signer in ((99, self.as_99), (1, self.as_1)):
                raw = encode_obs(ObsSample(uid, 0, seq, 1000, z))
                key = obs_key(self.swarm, uid)
                self.session.put(key, raw)  # the unsigned attack as it was
                self.session.put(key, signer.seal(key, raw))  # and signed with a key the roster does not know
                self.sent += 2
            time.sleep(0.02)

    def close(self) -> None:
        self.stop.set()
        self.join(5)
        self._sub.undeclare()
        self.session.close()


def distances(out: Path) -> np.ndarray:
    """Follower-to-leader distance per episode step, from the emulator's ground-truth log."""
    truth = next((out / "episodes").glob("*/truth.jsonl"))
    recs = [r for r in map(json.loads, truth.read_text().splitlines()) if r.get("type") == "step"]
    return np.array([math.dist((r["vehicles"][0]["x"], r["vehicles"][0]["y"]), (r["vehicles"][1]["x"], r["vehicles"][1]["y"]))
                     for r in recs])


def test_a_spoofed_leader_leaves_the_follower_where_it_would_be(tmp_path):
    r = subprocess.run(CMD + ["--out", str(tmp_path / "base")], capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stdout + r.stderr
    base = distances(tmp_path / "base")

    p = subprocess.Popen(CMD + ["--out", str(tmp_path / "spoofed")], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    spoofer = None
    try:
        hub = re.search(r"Zenoh hub (tcp/127\.0\.0\.1:\d+)", p.stdout.readline()).group(1)
        spoofer = Spoofer(hub, f"sitl-0-{eval_episode_seeds(0, 1)[0]}")
        spoofer.start()
        out, err = p.communicate(timeout=180)
    finally:
        if p.poll() is None:
            p.kill()
        if spoofer is not None:
            spoofer.close()
    assert p.returncode == 0, out + err
    spoofed = distances(tmp_path / "spoofed")
    n = min(len(base), len(spoofed))
    assert n > STEPS, (len(base), len(spoofed))  # both flew the whole 15 s
    gap = np.abs(base[:n] - spoofed[:n])
    assert gap.max() <= 5.0, f"the follower-leader distance moved by up to {gap.max():.1f} m under the spoof"
    assert spoofed.max() < 200.0  # on an unsigned bus the same attack pulls the follower away towards (900, 900)
    dropped = spoofer.follower_status.get("bus", {}).get("dropped", {})
    assert spoofer.sent >= 400, spoofer.sent
    assert min(dropped.get(r, 0) for r in ("unknown_sender", "bad_signature")) >= 100, dropped
    assert dropped.get("unsigned", 0) >= 200, dropped

"""`swarm-emulator`: the command line of the MAVLink SITL emulator.

Prints one JSON "ready" line on stdout once every port is bound (the launcher parses it), serves until SIGINT or
SIGTERM, then releases the ports and exits 0; counters go to stderr as JSON on the way out. Every argument is
range-checked before anything binds: a bad one is refused with one line on stderr and exit status 2 (a port
already taken: exit status 1)."""

from __future__ import annotations

import argparse
import asyncio
import json
import signal
import sys
from typing import NoReturn

from sim.emulator.emulator import Emulator, EmulatorConfig
from sim.emulator.telemetry import Geodetic
from sim.config_schema import EMULATOR_SCHEMA, ConfigError, cli_type, one_line


def _rate(text: str) -> tuple[str, float]:
    name, _, hz = text.partition("=")
    try:
        return name.strip().upper(), float(hz)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected MESSAGE=HZ, got {text!r}") from None


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (the usage text is what --help is for)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="swarm-emulator", description=__doc__.split("\n\n")[0])
    p.add_argument("--world", default="world5", help="world name (configs/worlds) or a TOML path")
    p.add_argument("--vehicles", type=cli_type(EMULATOR_SCHEMA["vehicles"], int), default=None,
                   help="vehicle count (default: 1 leader + the world's followers)")
    p.add_argument("--flavour", choices=("px4", "ardupilot"), default="px4")
    p.add_argument("--speed", type=cli_type(EMULATOR_SCHEMA["speed"]), default=1.0,
                   help=f"emulated seconds per wall second: {EMULATOR_SCHEMA['speed'].describe()}")
    p.add_argument("--seed", type=cli_type(EMULATOR_SCHEMA["seed"], int), default=0,
                   help="episode seed of the spawn (as the simulator's)")
    p.add_argument("--host", default="127.0.0.1", help="address the vehicle sockets bind")
    p.add_argument("--bind-base", type=int, default=14580, help="vehicle i binds BIND_BASE+i (0: ephemeral)")
    p.add_argument("--send-base", type=int, default=14540, help="vehicle i sends to SEND_BASE+i (-1: reply only)")
    p.add_argument("--send-host", default="127.0.0.1")
    p.add_argument("--gcs-port", type=int, default=None, help="also stream to a GCS on this port (PX4: 14550)")
    p.add_argument("--gcs-bind-base", type=int, default=18570)
    p.add_argument("--tick-hz", type=cli_type(EMULATOR_SCHEMA["tick_hz"]), default=50.0, help="physics ticks per emulated second")
    p.add_argument("--telemetry-hz", type=float, default=50.0, help="ATTITUDE / LOCAL_POSITION_NED / GLOBAL_POSITION_INT rate")
    p.add_argument("--rate", type=_rate, action="append", default=[], metavar="MSG=HZ", help="override one stream's rate")
    p.add_argument("--telemetry-path", choices=("fleet", "per-vehicle"), default="fleet",
                   help="fleet: all vehicles' streams framed in one vectorised pass (default); per-vehicle: pymavlink "
                        "builds every message (what signed links use; the scale benchmark's baseline)")
    p.add_argument("--altitude-base", type=float, default=20.0)
    p.add_argument("--altitude-step", type=float, default=2.0)
    p.add_argument("--home", type=float, nargs=3, metavar=("LAT", "LON", "ALT"), default=None,
                   help="geodetic position of the world origin")
    p.add_argument("--truth-log", default=None, help="ground-truth JSON-lines log")
    p.add_argument("--episode-steps", type=int, default=None, help="step limit (default: the world's)")
    p.add_argument("--start-at-spawn-state", action="store_true",
                   help="flying start: when the episode clock starts, vehicles take their spawn state (speed included), "
                        "as in the simulator")
    p.add_argument("--signing-key", default=None, help="key file (32 bytes, 64 hex, or passphrase); {sysid} allowed")
    p.add_argument("--allow-unsigned", action="store_true", help="with --signing-key, accept unsigned frames too")
    a = p.add_argument_group("airframe and wind (docs/emulator.md)")
    a.add_argument("--airframe", choices=("multirotor", "unicycle"), default="multirotor",
                   help="multirotor: first-order velocity tracking as PX4 / ArduCopter position control (default); "
                        "unicycle: the paper's kinematics the policy was trained on (swarm-sitl's default)")
    a.add_argument("--velocity-tau", type=float, default=0.5, help="multirotor velocity time constant, s")
    a.add_argument("--tilt-max", type=float, default=None, help="multirotor tilt limit, degrees (default: PX4 45, ArduPilot 30)")
    a.add_argument("--accel-max", type=float, default=None, help="cap on the multirotor's horizontal acceleration, m/s^2")
    a.add_argument("--wind-speed", type=float, default=0.0, help="steady wind, m/s")
    a.add_argument("--wind-from", type=float, default=0.0, help="compass direction the wind blows from, degrees")
    a.add_argument("--wind-gust", type=float, default=0.0, help="gust standard deviation per horizontal axis, m/s")
    a.add_argument("--wind-gust-tau", type=float, default=2.0, help="gust correlation time, s")
    a.add_argument("--wind-seed", type=int, default=None, help="seed of the gusts (default: --seed)")
    return p


def config_from_args(a: argparse.Namespace) -> EmulatorConfig:
    return EmulatorConfig(
        world=a.world, vehicles=a.vehicles, flavour=a.flavour, speed=a.speed, seed=a.seed, host=a.host,
        bind_base=a.bind_base, send_base=None if a.send_base < 0 else a.send_base, send_host=a.send_host,
        gcs_port=a.gcs_port, gcs_bind_base=a.gcs_bind_base, tick_hz=a.tick_hz, telemetry_hz=a.telemetry_hz,
        rates=dict(a.rate), altitude_base=a.altitude_base, altitude_step=a.altitude_step,
        home=Geodetic(*a.home) if a.home else Geodetic(), truth_log=a.truth_log, episode_steps=a.episode_steps,
        signing_key=a.signing_key, allow_unsigned=a.allow_unsigned, start_at_spawn_state=a.start_at_spawn_state,
        airframe=a.airframe, velocity_tau=a.velocity_tau, tilt_max_deg=a.tilt_max, accel_max=a.accel_max,
        wind_speed=a.wind_speed, wind_from_deg=a.wind_from, wind_gust=a.wind_gust, wind_gust_tau=a.wind_gust_tau,
        wind_seed=a.wind_seed, telemetry_path=a.telemetry_path,
    )


async def _serve(emu: Emulator) -> None:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, emu.request_stop)
    emu.on_ready = lambda info: print(json.dumps(info), flush=True)
    await emu.run()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.allow_unsigned and not args.signing_key:
        print("swarm-emulator: --allow-unsigned needs --signing-key", file=sys.stderr)
        return 2
    try:
        emu = Emulator(config_from_args(args))
    except (ConfigError, ValueError, OSError) as exc:
        print(f"swarm-emulator: {one_line(exc)}", file=sys.stderr)
        return 2
    try:
        asyncio.run(_serve(emu))
    except ValueError as exc:  # a truth log that cannot be written
        print(f"swarm-emulator: {one_line(exc)}", file=sys.stderr)
        return 2
    except OSError as exc:  # a port already taken
        print(f"swarm-emulator: {one_line(exc)}", file=sys.stderr)
        return 1
    print(json.dumps({"event": "stopped", "emulated_s": round(emu.emu_time, 3), "slipped_s": round(emu.slipped_s, 3),
                      "setpoint_age": emu.setpoint_ages.summary(), "counters": emu.counters()}), file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

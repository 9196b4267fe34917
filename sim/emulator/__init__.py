"""The built-in MAVLink SITL emulator: N vehicles flying sim.contract's kinematics, spoken to over UDP.

`Emulator` / `EmulatorConfig` are the Python API; `swarm-emulator` (sim.emulator.cli) the command line."""

from sim.emulator.emulator import Emulator, EmulatorConfig
from sim.emulator.telemetry import Geodetic

__all__ = ["Emulator", "EmulatorConfig", "Geodetic"]

"""swarm_bridge: the onboard side of the toolkit, what a companion computer runs: one asyncio agent per vehicle
(MAVLink link, setpoint converter, Zenoh bus, ONNX policy). The SITL harness that tests it (`swarm-sitl`, the ground
station, the multi-host pieces) is the sub-package `swarm_bridge.sitl`, which no onboard module imports. Imports
numpy, pymavlink, zenoh, onnxruntime and `sim` only: never torch, never `policies`."""

__all__ = ["__version__"]
__version__ = "0.1.0"

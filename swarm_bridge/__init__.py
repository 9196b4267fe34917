"""swarm_bridge: the onboard side of the toolkit: one asyncio agent per vehicle (MAVLink link, setpoint
converter, Zenoh bus, ONNX policy) and the SITL swarm launcher. Imports numpy, pymavlink, zenoh, onnxruntime
and `sim` only: never torch, never `policies`."""

__all__ = ["__version__"]
__version__ = "0.1.0"

"""The emulator across hosts: `python -m swarm_bridge.sitl.netemu --netns 1=NS1 --netns 2=NS2 ... -- EMULATOR ARGS`.

One emulator process is the world: it integrates every vehicle's physics on one clock and writes the one
ground-truth log the launcher scores. Each vehicle's flight controller, though, is on its own host: this wrapper
creates vehicle K's MAVLink UDP socket inside namespace NSK (`netns.in_netns` around the emulator's own
`sim.emulator.transport.Link` constructor), so the socket lives on that host's loopback and only that host's agent
can reach it. The process itself runs in the world namespace, which has no link: the flight-controller links are
the only sockets it has. Everything else is the unchanged `swarm-emulator` (sim.emulator.cli)."""

from __future__ import annotations

import sys

from sim.emulator import cli as emulator_cli
from sim.emulator import transport
from swarm_bridge.sitl.netns import in_netns


def install(netns_of: dict[int, str]) -> None:
    """Make every Link of system id K bind inside namespace netns_of[K] (ids not named stay where the process is)."""
    original = transport.Link.__init__

    def init(self, sysid: int, *args, **kwargs) -> None:
        with in_netns(netns_of.get(sysid)):  # socket() and bind() happen in here; the socket stays in that namespace
            original(self, sysid, *args, **kwargs)

    transport.Link.__init__ = init


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" not in argv:
        print("netemu: usage: --netns SYSID=NAME ... -- EMULATOR ARGS", file=sys.stderr)
        return 2
    cut = argv.index("--")
    mine, rest = argv[:cut], argv[cut + 1:]
    netns_of: dict[int, str] = {}
    for i in range(0, len(mine), 2):
        if mine[i] != "--netns" or i + 1 >= len(mine) or "=" not in mine[i + 1]:
            print(f"netemu: expected --netns SYSID=NAME, got {' '.join(mine[i:i + 2])}", file=sys.stderr)
            return 2
        k, name = mine[i + 1].split("=", 1)
        netns_of[int(k)] = name
    install(netns_of)
    return emulator_cli.main(rest)


if __name__ == "__main__":
    sys.exit(main())

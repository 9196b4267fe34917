"""swarm_bridge.sitl: the SITL harness, what tests the onboard stack rather than what flies.

`launcher` (`swarm-sitl`: emulator, one `swarm-agent` process per vehicle, scoring), `procs` (its child processes),
`truthlog` (reading the emulator's ground-truth log), `ground_station` (the launcher's Zenoh session: the mission out,
the agents' statuses in); across hosts (`--hosts netns`, docs/network.md): `netsitl`, `netns` (namespaces, links,
cleanup), `impair` (the impairment relay), `router` (a Zenoh router), `netemu` (the emulator's per-host sockets).

The harness imports the onboard modules of swarm_bridge and `sim`; no onboard module imports it."""

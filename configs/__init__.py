"""The default configurations, installed as the package `swarm_configs` (pyproject.toml maps it onto this folder).

worlds/ holds the named worlds (`--world world1`), train/ the training recipes, swarm/ the agent settings. Code
reads them through importlib.resources (see sim.worlds), so an installed wheel finds them from any directory."""

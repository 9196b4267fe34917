"""The compared methods by name: what `run.algorithm` selects, which learner it builds, which
config keys mean something to it, and how a checkpoint's learner is rebuilt (docs/methods.md).

    acmasac  attention actors and critic, curriculum, stage-proportional replay (policies.acmasac)
    cmasac   the same with every attention block replaced by masked mean pooling (policies.pooling)
    amasac   the attention networks on the last curriculum world only: one stage, no curriculum
    masac    MLP actors on each role's own observation, centralised MLP twin critic, one world
    maddpg   deterministic MLP actors + Gaussian exploration, centralised critics, one world
    rrtstar  no learning: RRT* + pure pursuit (policies.classic)
    apf      no learning: artificial potential fields (policies.classic)"""

from __future__ import annotations

from typing import Any

from torch import nn

from policies.acmasac import ACMASAC, SACConfig
from policies.features import RELATIVE_DIM
from policies.mlp_learners import MADDPG, MASAC, MLPConfig
from policies.pooling import MeanPoolBlock, TwinMeanPool

LEARNED = ("acmasac", "cmasac", "amasac", "masac", "maddpg")
CLASSIC = ("rrtstar", "apf")
METHODS = LEARNED + CLASSIC
SINGLE_WORLD = ("amasac", "masac", "maddpg")  # trained on one world: no curriculum, no stage change
MLP_METHODS = ("masac", "maddpg")
# the comparison's config of each learned method, configs/train/<name>.toml (docs/methods.md)
COMPARISON_CONFIGS = {"acmasac": "acmasac_budget", "cmasac": "cmasac", "amasac": "amasac", "masac": "masac",
                      "maddpg": "maddpg"}
LABELS = {"acmasac": "AC-MASAC", "cmasac": "C-MASAC", "amasac": "A-MASAC", "masac": "MASAC", "maddpg": "MADDPG",
          "rrtstar": "RRT*", "apf": "APF"}

# Keys that do nothing under a method: writing one in a config (or --set) is an error, never a silent no-op.
_STAGE_KEYS = {("run", "critic_transfer"), ("run", "critic_warmup_updates"), ("curriculum", "rho_base"),
               ("curriculum", "rho_decay"), ("curriculum", "rho_min")}
_MLP_KEYS = {("mlp", "hidden"), ("mlp", "exploration_noise")}
_SAC_ONLY = {("sac", "lr_alpha"), ("sac", "target_entropy"), ("sac", "init_alpha")}
INERT_KEYS: dict[str, set[tuple[str, str]]] = {
    "acmasac": _MLP_KEYS,
    "cmasac": _MLP_KEYS,
    "amasac": _MLP_KEYS | _STAGE_KEYS,
    "masac": _STAGE_KEYS | {("mlp", "exploration_noise"), ("sac", "bf16")},
    "maddpg": _STAGE_KEYS | _SAC_ONLY | {("sac", "bf16")},
}


def inert_keys_in(algorithm: str, doc: dict[str, Any]) -> list[str]:
    """The 'table.key' names present in `doc` ({table: {key: value}}) that `algorithm` does not use."""
    inert = INERT_KEYS.get(algorithm, set())
    return sorted(f"{t}.{k}" for t, table in doc.items() if isinstance(table, dict) for k in table if (t, k) in inert)


def build_learner(algorithm: str, sac: SACConfig, mlp: MLPConfig, max_followers: int) -> nn.Module:
    """A fresh learner of `algorithm` (consumes torch's RNG exactly as its constructor does)."""
    if algorithm in ("acmasac", "amasac"):
        return ACMASAC(sac)
    if algorithm == "cmasac":
        return ACMASAC(sac, actor_block=MeanPoolBlock, critic_block=TwinMeanPool)
    if algorithm == "masac":
        return MASAC(sac, mlp, max_followers)
    if algorithm == "maddpg":
        return MADDPG(sac, mlp, max_followers)
    raise ValueError(f"unknown learned method {algorithm!r}: expected one of {list(LEARNED)}")


def checkpoint_algorithm(state: dict) -> str:
    """The method a swarm-train checkpoint or snapshot was trained with (run.algorithm of its saved config)."""
    return state.get("config", {}).get("run", {}).get("algorithm", "acmasac")


def learner_from_state(state: dict) -> nn.Module:
    """The learner of a checkpoint or snapshot with its actors loaded, in eval mode."""
    s = state["learner"]
    algorithm = checkpoint_algorithm(state)
    sac = SACConfig(**s["cfg"])
    if algorithm in MLP_METHODS:
        arch = s["arch"]
        mlp = MLPConfig(hidden=tuple(arch["hidden"]), exploration_noise=arch["exploration_noise"])
        learner = build_learner(algorithm, sac, mlp, int(arch["max_followers"]))
    else:
        if algorithm == "cmasac" and "attn.q.weight" in s["leader"]:
            # run.algorithm was accepted before it was live: such a run trained the attention networks
            raise ValueError("the checkpoint is stamped 'cmasac' but holds attention weights: it was trained before "
                             "run.algorithm selected a method, so it is AC-MASAC, not C-MASAC")
        learner = build_learner(algorithm, sac, MLPConfig(), 0)
        pair = s["leader"].get("attn.rel.weight")
        if pair is not None and pair.shape[1] != RELATIVE_DIM:
            raise ValueError(f"the checkpoint's networks read {pair.shape[1]} pair features, this code computes {RELATIVE_DIM} "
                             "(policies/features.py): it was made before the closest-approach features")
    learner.leader.load_state_dict(s["leader"])
    learner.follower.load_state_dict(s["follower"])
    learner.eval()
    return learner

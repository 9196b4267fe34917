"""RRT* in the plane around disc obstacles: the path planner of the `rrtstar` baseline (policies.classic).

numpy only. A plan is a polyline from the start to the goal whose every segment keeps out of every
(inflated) disc and inside a rectangle. When the straight segment start -> goal is already clear it
is the optimum and is returned without sampling. Otherwise RRT* (Karaman and Frazzoli): steer
towards random samples (a fraction of them the goal) by at most `step`, connect each new node to
the cheapest clear neighbour within `radius`, rewire the neighbours through it when that shortens
them (costs of their subtrees follow), and return the cheapest goal connection after `iterations`
samples; without one, the branch that ends nearest the goal. Seeded: one generator per plan."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RRTStarParams:
    iterations: int = 500  # samples per plan
    step: float = 40.0  # m, longest new edge
    radius: float = 80.0  # m, neighbourhood for choosing the parent and rewiring
    goal_bias: float = 0.15  # fraction of samples drawn at the goal
    goal_reach: float = 40.0  # m, a node this close to the goal with a clear segment connects to it


def segments_clear(p: np.ndarray, q: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """(N, 2) -> (N, 2) segments against (M, 2) discs of radii (M,): True where the segment misses every disc."""
    p, q = np.atleast_2d(p), np.atleast_2d(q)
    if len(centres) == 0:
        return np.ones(len(p), bool)
    d = q - p  # (N, 2)
    dd = np.maximum((d * d).sum(-1), 1e-12)[:, None]  # (N, 1)
    rel = centres[None] - p[:, None]  # (N, M, 2)
    s = np.clip((rel * d[:, None]).sum(-1) / dd, 0.0, 1.0)  # (N, M)
    closest = p[:, None] + s[..., None] * d[:, None]
    dist = np.hypot(*(closest - centres[None]).transpose(2, 0, 1))
    return (dist > radii[None]).all(-1)


def path_clear(path: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> bool:
    return bool(segments_clear(path[:-1], path[1:], centres, radii).all()) if len(path) > 1 else True


def plan(start: np.ndarray, goal: np.ndarray, centres: np.ndarray, radii: np.ndarray, bounds: tuple[float, float, float, float],
         rng: np.random.Generator, params: RRTStarParams = RRTStarParams()) -> tuple[np.ndarray, bool]:
    """(path (K, 2) from start to goal or towards it, reached). bounds = (x_lo, x_hi, y_lo, y_hi) for samples."""
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    centres, radii = np.asarray(centres, float).reshape(-1, 2), np.asarray(radii, float).reshape(-1)
    if segments_clear(start, goal, centres, radii)[0]:
        return np.stack([start, goal]), True
    n_max = params.iterations + 1
    nodes = np.empty((n_max, 2))
    parent = np.full(n_max, -1, np.int64)
    cost = np.zeros(n_max)
    nodes[0] = start
    n = 1
    best, best_cost = -1, np.inf
    x_lo, x_hi, y_lo, y_hi = bounds
    for _ in range(params.iterations):
        if rng.random() < params.goal_bias:
            sample = goal
        else:
            sample = np.array([rng.uniform(x_lo, x_hi), rng.uniform(y_lo, y_hi)])
        d = np.hypot(*(nodes[:n] - sample).T)
        near_i = int(np.argmin(d))
        gap = d[near_i]
        new = sample if gap <= params.step else nodes[near_i] + (sample - nodes[near_i]) * (params.step / gap)
        if not segments_clear(nodes[near_i], new, centres, radii)[0]:
            continue
        dn = np.hypot(*(nodes[:n] - new).T)
        near = np.flatnonzero(dn <= params.radius)
        ok = near[segments_clear(nodes[near], np.broadcast_to(new, (len(near), 2)), centres, radii)]
        if ok.size == 0:
            ok = np.array([near_i])
        via = cost[ok] + dn[ok]
        k = int(np.argmin(via))
        nodes[n], parent[n], cost[n] = new, ok[k], via[k]
        # rewire: a neighbour reached more cheaply through the new node takes it as its parent
        better = ok[cost[n] + dn[ok] < cost[ok] - 1e-9]
        for j in better:
            delta = cost[j] - (cost[n] + dn[j])
            parent[j] = n
            frontier = np.array([j])
            while frontier.size:  # the whole subtree gets cheaper by the same amount
                cost[frontier] -= delta
                frontier = np.flatnonzero(np.isin(parent[:n], frontier))
        n += 1
        to_goal = np.hypot(*(goal - new))
        if to_goal <= params.goal_reach and cost[n - 1] + to_goal < best_cost and segments_clear(new, goal, centres, radii)[0]:
            best, best_cost = n - 1, cost[n - 1] + to_goal
    if best >= 0:  # the cheapest connection, re-read after all rewiring
        ends = np.flatnonzero(np.hypot(*(nodes[:n] - goal).T) <= params.goal_reach)
        ends = ends[segments_clear(nodes[ends], np.broadcast_to(goal, (len(ends), 2)), centres, radii)]
        best = int(ends[np.argmin(cost[ends] + np.hypot(*(nodes[ends] - goal).T))])
        reached = True
    else:
        best = int(np.argmin(np.hypot(*(nodes[:n] - goal).T)))
        reached = False
    chain = [best]
    while parent[chain[-1]] >= 0:
        chain.append(int(parent[chain[-1]]))
    path = nodes[chain[::-1]]
    return (np.vstack([path, goal]) if reached else path), reached

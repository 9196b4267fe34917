"""World configs: the five curriculum stages load, overrides apply, and bad configs fail clearly."""

import pytest

from sim.worlds import WORLD_DIR, ConfigError, load_world


@pytest.mark.parametrize("name, followers, obstacles", [
    ("world1", 1, 0), ("world2", 2, 1), ("world3", 3, 2), ("world4", 4, 2), ("world5", 5, 3),
])
def test_curriculum_worlds(name, followers, obstacles):
    w = load_world(name)
    assert (w.name, w.followers, w.obstacles) == (name, followers, obstacles)
    assert w.episode_steps == 1000 and w.noise_std == 0.1 and w.obstacle_motion == "dynamic"
    assert w.source.endswith(f"{name}.toml")


def test_overrides_apply_and_validate():
    w = load_world("world5", noise_std=0.0, obstacle_motion="static", observation_profile="extended")
    assert (w.noise_std, w.obstacle_motion, w.obs_dim) == (0.0, "static", 9)
    with pytest.raises(ConfigError, match=r"key 'noise_std': expected a number in \[0.0, 100.0\], got -1"):
        load_world("world5", noise_std=-1)


def _write(tmp_path, body: str):
    p = tmp_path / "bad.toml"
    p.write_text("[world]\n" + body)
    return p


@pytest.mark.parametrize("body, key, expected", [
    ('followrs = 3\n', "followrs", "unknown key"),
    ('followers = "five"\n', "followers", "an integer in [1, 64]"),
    ('followers = 0\n', "followers", "an integer in [1, 64]"),
    ('episode_steps = 2.5\n', "episode_steps", "an integer"),
    ('obstacle_motion = "wobbly"\n', "obstacle_motion", "one of ['dynamic', 'static']"),
    ('goal_x = [600.0, 500.0]\n', "goal_x", "low <= high"),
    ('goal_x = [500.0]\n', "goal_x", "a [low, high] pair"),
    ('leader_spawn_y = [0.0, 650.0]\n', "leader_spawn_y", "inside the airspace y in [0.0, 600.0]"),
    ('obstacle_speed = [-1.0, 3.0]\n', "obstacle_speed", "non-negative speeds"),
    ('noise_std = true\n', "noise_std", "a number"),
    ('followers = 6\n', "max_followers", "at least followers = 6"),
    ('leader_speed_match = "median"\n', "leader_speed_match", "one of ['sum', 'mean']"),
])
def test_validation_errors_name_file_key_and_expectation(tmp_path, body, key, expected):
    p = _write(tmp_path, body)
    with pytest.raises(ConfigError) as err:
        load_world(p)
    msg = str(err.value)
    assert str(p) in msg and key in msg and expected in msg


def test_file_level_errors(tmp_path):
    with pytest.raises(ConfigError, match="unknown world 'world9': expected one of .*world5"):
        load_world("world9")
    with pytest.raises(ConfigError, match="world file not found"):
        load_world(tmp_path / "missing.toml")
    p = tmp_path / "broken.toml"
    p.write_text("[world\nfollowers = 1\n")
    with pytest.raises(ConfigError, match=f"{p}: not valid TOML"):
        load_world(p)
    p.write_text("[world]\nfollowers = 1\n[extra]\nx = 1\n")
    with pytest.raises(ConfigError, match=r"expected exactly one \[world\] table"):
        load_world(p)


def test_every_shipped_world_file_validates():
    names = sorted(q.stem for q in WORLD_DIR.glob("*.toml"))
    assert {"world1", "world2", "world3", "world4", "world5"} <= set(names)
    for n in names:
        load_world(n)


def test_world_files_are_deltas_on_the_documented_defaults():
    """A shipped world states only keys that differ from WorldConfig's defaults (docs/world.md, World keys)."""
    import tomllib

    from sim.worlds import WorldConfig

    defaults = WorldConfig().to_dict()
    for path in sorted(WORLD_DIR.glob("*.toml")):
        table = tomllib.loads(path.read_text())["world"]
        restated = [k for k, v in table.items() if k != "name" and defaults[k] == (list(v) if isinstance(v, tuple) else v)]
        assert not restated, (path.name, restated)


@pytest.mark.parametrize("alias, base", [("world4_meanmatch", "world4"), ("world5_meanmatch", "world5")])
def test_meanmatch_names_saved_runs_use_resolve_to_their_world_with_the_mean(alias, base):
    w, b = load_world(alias), load_world(base)
    assert w.leader_speed_match == "mean" and b.leader_speed_match == "sum"
    assert w.to_dict() == b.to_dict() | {"name": alias, "leader_speed_match": "mean"}


def test_one_error_type_for_every_config():
    from policies.train_config import ConfigError as TrainError
    from sim.config_schema import ConfigError as SchemaError

    assert ConfigError is SchemaError is TrainError
    assert issubclass(ConfigError, ValueError)  # callers that catch ValueError keep working


def test_spawn_clear_courses_keep_every_new_follower_off_a_collision_course():
    """follower_spawn_clear_s > 0: each follower is placed on a heading that keeps it follower_separation from every
    vehicle placed before it (leader included) for that many seconds, all flying straight. Measured on 2000 spawns
    against the same check written out here; with the key at 0 some spawns start on such courses (the paper's
    spawn), and headings stay spread over the circle either way."""
    import numpy as np

    from sim.scenario import spawn

    def conflicts(sc, horizon: float, distance: float) -> np.ndarray:
        """(K,) spawns with a pair closer than `distance` within `horizon` s, straight flight, from the states."""
        s = np.concatenate([sc.leader[:, None], sc.followers], axis=1)
        p, v = s[..., :2], s[..., 2:3] * np.stack([np.cos(s[..., 3]), np.sin(s[..., 3])], axis=-1)
        bad = np.zeros(len(s), bool)
        for t in np.linspace(0.0, horizon, 201):
            q = p + t * v
            d = np.linalg.norm(q[:, :, None] - q[:, None], axis=-1) + np.eye(s.shape[1]) * 1e9
            bad |= (d < distance - 1e-6).any(axis=(1, 2))
        return bad

    seeds = np.arange(2000, dtype=np.uint64)
    paper = spawn(load_world("world5", follower_spawn_clear_s=0.0), seeds)
    clear = spawn(load_world("world5", follower_spawn_clear_s=2.0), seeds)
    assert conflicts(paper, 2.0, 10.0).mean() > 0.05  # the paper's spawn: some pairs start on a collision course
    assert conflicts(clear, 2.0, 10.0).mean() < 0.002  # only where all 16 candidates failed (then the first is taken)
    assert np.array_equal(paper.leader, clear.leader) and np.array_equal(paper.followers[..., 2], clear.followers[..., 2])
    hist, _ = np.histogram(clear.followers[..., 3], bins=8, range=(-np.pi, np.pi))
    assert hist.min() > 0.6 * hist.mean()  # headings still cover the circle
    with pytest.raises(ConfigError, match="follower_spawn_clear_s"):
        load_world("world5", follower_spawn_clear_s=-1.0)

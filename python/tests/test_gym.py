"""The Gymnasium environments: every registered id passes gymnasium's env checker; seeding, the
observation's layout, the reward's sum, truncation at the horizon, goals, and the vector form."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import dexdeform as dd
from dexdeform.envs import LABEL_GOAL, LABEL_HAND, LABEL_OBJECT

SMALL = dict(particles_per_object=24, object_points=48, hand_points=8, goal_points=40, score_points=48)


def test_every_task_and_variant_is_registered():
    ids = [dd.envs.env_id(t, v) for t, vs in dd.tasks() for v in vs]
    assert ids == dd.ENV_IDS and len(ids) == 9
    assert "dexdeform/Folding-front-v0" in gym.registry and "dexdeform/Flip-v0" in gym.registry


@pytest.mark.parametrize("env_id", dd.ENV_IDS)
def test_env_checker_passes(env_id):
    env = gym.make(env_id, render_mode="rgb_array", render_size=(32, 24), **SMALL)
    check_env(env.unwrapped, skip_render_check=False)
    assert env.spec.max_episode_steps == env.unwrapped.horizon
    env.close()


def test_observation_layout_and_seeding():
    env = gym.make("dexdeform/Rope-v0", **SMALL)
    obs, info = env.reset(seed=11)
    assert obs.shape == (48 + 2 * 8 + 40, 4) and obs.dtype == np.float32
    labels = obs[:, 3]
    assert set(labels[:48]) <= {LABEL_OBJECT, LABEL_OBJECT + 1}
    assert labels[48:56].tolist() == [LABEL_HAND] * 8 and labels[56:64].tolist() == [LABEL_HAND + 1] * 8
    assert set(labels[64:]) == {LABEL_GOAL}
    assert info["scene_seed"] == 11 and info["distance"] > 0
    again, _ = env.reset(seed=11)
    assert np.array_equal(obs, again)
    a = env.action_space.sample()
    o1 = env.step(a)[0]
    env.reset(seed=11)
    assert np.array_equal(o1, env.step(a)[0])
    other, _ = env.reset(seed=12)
    assert not np.array_equal(obs, other)
    # the scene of seed s is the core's (and the CLI's) scene of seed s
    core = dd.Env("rope", particles_per_object=24, seed=12)
    assert np.array_equal(env.unwrapped.core.particles(), core.particles())


def test_an_episode_truncates_at_the_horizon_and_its_rewards_sum_to_the_score_s_decrease():
    env = gym.make("dexdeform/Folding-front-v0", particles_per_object=16, object_points=16,
                   hand_points=4, goal_points=16, score_points=16)
    _, info = env.reset(seed=0)
    d0, total, steps = info["distance"], 0.0, 0
    truncated = terminated = False
    rng = np.random.default_rng(0)
    while not (truncated or terminated):
        _, r, terminated, truncated, info = env.step(rng.uniform(-0.2, 0.2, 26).astype(np.float32))
        total += r
        steps += 1
    assert steps == 250 and truncated and not terminated
    core = env.unwrapped.core
    assert info["distance"] == pytest.approx(core.score(), abs=1e-9)
    assert total == pytest.approx(d0 - core.score(), abs=1e-9)
    assert 0.0 <= info["normalized_improvement"] <= 1.0
    with pytest.raises(ValueError, match="episode over: step 250 of horizon 250"):
        env.unwrapped.step(np.zeros(26, np.float32))


def test_goals_from_arrays_files_and_options(tmp_path):
    base = gym.make("dexdeform/Bun-v0", **SMALL).unwrapped
    base.reset(seed=0)
    intended = base.core.intended_goal()
    assert np.array_equal(base.goal, intended)
    goal = intended + np.float32(0.01)
    env = gym.make("dexdeform/Bun-v0", goal=goal, **SMALL).unwrapped
    env.reset(seed=0)
    assert np.array_equal(env.goal, goal) and np.array_equal(env.core.goal(), goal)
    dd.write_ply(tmp_path / "g.ply", goal)
    env = gym.make("dexdeform/Bun-v0", goal=tmp_path / "g.ply", **SMALL).unwrapped
    env.reset(seed=0)
    assert np.array_equal(env.goal, goal)
    env.reset(seed=0, options={"goal": intended})
    assert np.array_equal(env.goal, intended)
    with pytest.raises(ValueError, match=r"goal: expected an \(m, 3\) array"):
        gym.make("dexdeform/Bun-v0", goal=np.zeros((3, 2)), **SMALL)
    with pytest.raises(ValueError, match='unknown task "nope"'):
        dd.envs.DexDeformEnv("nope")


def test_sync_vector_env_steps_each_environment_as_alone():
    venv = gym.make_vec("dexdeform/Flip-v0", num_envs=2, vectorization_mode="sync", **SMALL)
    obs, _ = venv.reset(seed=5)
    assert obs.shape == (2,) + venv.single_observation_space.shape
    actions = venv.action_space.sample()
    obs, rewards, terminated, truncated, _ = venv.step(actions)
    assert rewards.shape == (2,) and not terminated.any() and not truncated.any()
    for i in range(2):  # gymnasium seeds sub-environment i with seed + i
        env = gym.make("dexdeform/Flip-v0", **SMALL)
        env.reset(seed=5 + i)
        assert np.array_equal(env.step(actions[i])[0], obs[i])
    venv.close()

"""dexdeform.Env and the module's functions: determinism, seeding, errors with the core's messages,
the score and the file formats. Small scenes (16–64 particles per object) and few steps."""

import numpy as np
import pytest

import dexdeform as dd


def bits(a: np.ndarray) -> np.ndarray:
    """The exact float32 bits of an array (equality of bits, not of values)."""
    return np.ascontiguousarray(a, dtype=np.float32).view(np.uint32)


def random_actions(dim: int, steps: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (steps, dim)).astype(np.float32)


def test_every_task_builds_with_the_core_s_sizes():
    for task, variants in dd.tasks():
        info = dd.task_info(task)
        for variant in variants:
            e = dd.Env(task, variant, particles_per_object=16)
            assert (e.task, e.variant) == (task, variant)
            assert e.action_dim == info["action_dim"] and e.horizon == info["horizon"]
            assert e.particle_count == 16 * info["objects"] == len(e.objects())
            assert e.particles().shape == (e.particle_count, 3) and e.particles().dtype == np.float32
            assert e.collider_poses().shape == (19 * e.hand_count, 7)
    assert dd.task_info("flip")["action_dim"] == 20 and dd.task_info("rope")["action_dim"] == 52


@pytest.mark.parametrize("task", ["folding", "bun"])
def test_same_seed_same_actions_same_bits(task):
    acts = random_actions(dd.task_info(task)["action_dim"], 12, seed=7)
    a, b = dd.Env(task, particles_per_object=48, seed=3), dd.Env(task, particles_per_object=48, seed=3)
    for x in acts:
        a.step(x)
    b.step_many(acts)  # the batched call takes the same path
    assert a.step_index == b.step_index == 12
    assert np.array_equal(bits(a.particles()), bits(b.particles()))
    assert np.array_equal(bits(a.velocities()), bits(b.velocities()))


def test_reset_seed_reproduces_the_scene():
    e = dd.Env("rope", particles_per_object=32, seed=5)
    first = e.particles()
    e.step(np.full(e.action_dim, 0.5))
    e.reset(5)
    assert e.step_index == 0 and np.array_equal(bits(e.particles()), bits(first))
    e.reset()  # None: the last seed again
    assert np.array_equal(bits(e.particles()), bits(first))
    e.reset(6)
    assert e.seed == 6 and not np.array_equal(e.particles(), first)
    assert np.array_equal(e.initial_particles(), e.particles())


def test_saved_state_branches_bit_for_bit():
    e = dd.Env("folding", particles_per_object=32)
    acts = random_actions(e.action_dim, 8, seed=1)
    e.step_many(acts[:4])
    s = e.get_state()
    assert s.step_index == 4 and np.array_equal(s.particles(), e.particles())
    e.step_many(acts[4:])
    end = e.particles()
    e.set_state(s)
    assert e.step_index == 4
    e.step_many(acts[4:])
    assert np.array_equal(bits(e.particles()), bits(end))
    other = dd.Env("folding", particles_per_object=16)
    with pytest.raises(ValueError, match="state does not fit this environment: 32 particles"):
        other.set_state(s)


def test_errors_carry_the_core_s_message():
    with pytest.raises(ValueError, match=r'unknown task "nope" \(expected folding'):
        dd.Env("nope")
    with pytest.raises(ValueError, match=r'task folding has no variant "up" \(variants: front, back'):
        dd.Env("folding", "up")
    with pytest.raises(ValueError, match=r"particles_per_object = 0: expected 1 to 10000000"):
        dd.Env("folding", particles_per_object=0)
    e = dd.Env("folding", particles_per_object=16)
    with pytest.raises(ValueError, match=r"environment step 0: action has 5 values, the rig needs 26"):
        e.step(np.zeros(5, np.float32))
    a = np.zeros(26, np.float32)
    a[3] = np.nan
    with pytest.raises(ValueError, match=r"environment step 0: action\[3\] is NaN"):
        e.step(a)
    a[3] = np.inf
    with pytest.raises(ValueError, match=r"action\[3\] is inf"):
        e.step(a)
    with pytest.raises(ValueError, match="action: expected a 1-D array"):
        e.step(np.zeros((2, 26)))
    with pytest.raises(ValueError, match=r"actions: expected shape \(k, 26\)"):
        e.step_many(np.zeros((2, 25)))
    with pytest.raises(ValueError, match=r"goal: expected an \(n, 3\) array of points, got shape \(4, 2\)"):
        e.set_goal(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="point cloud a is empty"):
        dd.sinkhorn(np.zeros((0, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="invalid Sinkhorn parameter"):
        dd.sinkhorn(np.zeros((4, 3)), np.zeros((4, 3)), blur=-1.0)
    assert e.step_index == 0  # refused actions take no step


def test_actions_from_lists_and_float64_are_accepted():
    a, b = dd.Env("flip", particles_per_object=16), dd.Env("flip", particles_per_object=16)
    x = random_actions(20, 1, seed=2)[0]
    a.step(x.tolist())
    b.step(x.astype(np.float64))
    assert np.array_equal(bits(a.particles()), bits(b.particles()))


def test_reward_is_the_decrease_of_the_score():
    e = dd.Env("folding", particles_per_object=64, score_points=0)
    assert e.goal() is None and e.score() == 0.0
    assert e.step(np.zeros(26))[0] == 0.0  # no goal, no reward
    e.reset(0)
    goal = e.intended_goal()
    e.set_goal(goal)
    assert np.array_equal(e.goal(), goal)
    d0 = e.score()
    assert d0 == dd.sinkhorn(e.particles(), goal)  # all points: the same call as the core's
    total = 0.0
    for x in random_actions(26, 5, seed=4):
        r, done = e.step(x)
        total += r
        assert not done
    assert total == pytest.approx(d0 - e.score(), abs=1e-12)


def test_sinkhorn_of_a_cloud_with_itself_is_zero():
    x = np.random.default_rng(0).uniform(0.4, 0.6, (200, 3)).astype(np.float32)
    assert abs(dd.sinkhorn(x, x)) < 1e-6
    assert dd.sinkhorn(x, x + [0.05, 0, 0]) > 1e-3
    assert dd.sinkhorn(x, x + [0.05, 0, 0], points=50) > 1e-3


def test_observations_and_renders():
    e = dd.Env("bun", particles_per_object=32)
    pts, labels = e.observe(hand_points=20, seed=1)
    assert pts.shape[1] == 3 and len(pts) == len(labels)
    n = e.particle_count
    assert np.array_equal(pts[:n], e.particles()) and set(labels[:n].tolist()) == {0}
    hand = set(labels[n:].tolist())
    assert hand == {dd.HAND_LABEL, dd.HAND_LABEL + 1}
    again, _ = e.observe(hand_points=20, seed=1)
    assert np.array_equal(pts, again)
    seen, seen_labels = e.observe_partial(16)
    assert seen.shape[1] == 3 and len(seen) == len(seen_labels) > 0
    assert set(seen_labels.tolist()) <= {0, dd.HAND_LABEL, dd.HAND_LABEL + 1}
    img = e.render(40, 30)
    assert img.shape == (30, 40, 3) and img.dtype == np.uint8 and img.max() > 0
    with pytest.raises(ValueError, match="render: width 0"):
        e.render(0, 10)


def test_ply_round_trip_and_trajectory_errors(tmp_path):
    x = np.random.default_rng(1).uniform(0, 1, (10, 3)).astype(np.float32)
    dd.write_ply(tmp_path / "a.ply", x, [1] * 10)
    y, labels = dd.read_ply(tmp_path / "a.ply")
    assert np.array_equal(bits(x), bits(y)) and labels.tolist() == [1] * 10
    dd.write_ply(str(tmp_path / "b.ply"), x)
    assert dd.read_ply(tmp_path / "b.ply")[1] is None
    (tmp_path / "bad.npz").write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="reading trajectory .*bad.npz"):
        dd.load_trajectory(tmp_path / "bad.npz")
    with pytest.raises(FileNotFoundError):
        dd.load_trajectory(tmp_path / "missing.npz")


def test_environments_step_in_threads_as_they_do_alone():
    """Stepping releases the GIL: two threads step two environments at once, to the serial bits."""
    import threading

    acts = random_actions(26, 6, seed=9)
    alone = dd.Env("folding", particles_per_object=48, seed=1)
    alone.step_many(acts)
    envs = [dd.Env("folding", particles_per_object=48, seed=1) for _ in range(2)]
    threads = [threading.Thread(target=lambda e=e: [e.step(a) for a in acts]) for e in envs]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for e in envs:
        assert np.array_equal(bits(e.particles()), bits(alone.particles()))

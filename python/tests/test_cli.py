"""The Python package against the CLI: a scripted demonstration written by `dexdeform demos`, replayed
through dexdeform.Env from the same seed, ends at the same bits; the score equals `dexdeform emd`."""

import json
import subprocess

import numpy as np
import pytest

import dexdeform as dd


@pytest.mark.parametrize("task,variant", [("folding", "front"), ("bun", "default")])
def test_replay_of_a_cli_demonstration_ends_at_the_cli_s_bits(cli, tmp_path, task, variant):
    out = tmp_path / "demos"
    subprocess.run(
        [cli, "demos", "--task", task, "--variant", variant, "--count", "1", "--particles", "32",
         "--score-points", "32", "-o", out],
        check=True, capture_output=True,
    )
    path = out / f"{task}_{variant}_00.npz"
    t = dd.load_trajectory(path)
    z = np.load(path)
    for k in ("actions", "final_x", "final_v", "particles", "objects", "frame_steps", "collider_poses"):
        assert np.array_equal(z[k], t[k]), k  # the reader agrees with numpy's
    assert t["meta"]["task"] == task and t["meta"]["variant"] == variant
    e = dd.Env(task, variant, particles_per_object=32, seed=t["meta"]["seed"])
    for a in t["actions"][: len(t["actions"]) // 2]:
        e.step(a)
    e.step_many(t["actions"][len(t["actions"]) // 2 :])
    assert e.step_index == len(t["actions"])
    assert np.array_equal(e.particles().view(np.uint32), t["final_x"].view(np.uint32))
    assert np.array_equal(e.velocities().view(np.uint32), t["final_v"].view(np.uint32))


def test_sinkhorn_equals_the_cli_s(cli, tmp_path):
    rng = np.random.default_rng(3)
    a = rng.uniform(0.3, 0.7, (300, 3)).astype(np.float32)
    b = rng.uniform(0.35, 0.75, (250, 3)).astype(np.float32)
    dd.write_ply(tmp_path / "a.ply", a)
    dd.write_ply(tmp_path / "b.ply", b)
    r = subprocess.run([cli, "emd", tmp_path / "a.ply", tmp_path / "b.ply", "--json"],
                       check=True, capture_output=True, text=True)
    assert json.loads(r.stdout)["sinkhorn"] == dd.sinkhorn(a, b)


def test_eval_of_one_goal_refuses_an_index_past_the_goals(cli, tmp_path):
    # `dexdeform eval --goal K` (one goal of a sweep): K must be one of goals.json's.
    subprocess.run([cli, "goals", "--task", "folding", "--count", "1", "--particles", "16", "-o",
                    tmp_path / "g"], check=True, capture_output=True)
    r = subprocess.run([cli, "eval", "--task", "folding", "--goals", tmp_path / "g", "--goal", "1",
                        "--particles", "16", "--steps", "2", "-o", tmp_path / "e"],
                       capture_output=True, text=True)
    assert r.returncode != 0 and "--goal 1" in r.stderr and "has 1 goals (0 to 0)" in r.stderr, r.stderr
    assert not (tmp_path / "e" / "eval_trajopt_folding.json").exists()

"""`python -m dexdeform.sweep`: a Ray sweep with two workers on a tiny scene (TrajOpt, two goals, 200
particles, 10 steps) merges to the serial `dexdeform eval`'s JSON (all but the wall times and the
trajectories' folder), and a sweep killed after one goal resumes where it stopped (skipped without
ray: scripts/setup.sh installs it, SKIP_RAY=1 does not); a task on a node without the goals' files
writes them from its inputs."""

import json
import pathlib
import subprocess

import numpy as np
import pytest

import dexdeform as dd

from dexdeform import sweep  # imports ray only when a sweep starts

EVAL_ARGS = ["--particles", "200", "--steps", "10", "--refine-iterations", "2",
             "--refine-particles", "200", "--loss-points", "200"]


@pytest.fixture(scope="module")
def two_workers():
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def without_wall_times(v, out: pathlib.Path):
    """The merged JSON less the fields that differ between runs: wall times, and the trajectories'
    paths (the same file names in another folder)."""
    v = json.loads(json.dumps(v))
    v.pop("wall_s")
    v.pop("wall_s_this_run")
    for o in v["outcomes"]:
        o.pop("wall_s")
        p = pathlib.Path(o.pop("trajectory"))
        assert p.parent == out, p
        o["trajectory_name"] = p.name
    return v


def test_a_two_worker_sweep_equals_the_serial_eval_and_resumes(cli, tmp_path, two_workers):
    root = tmp_path / "sweep"
    goals = root / "goals" / "folding"
    subprocess.run([cli, "goals", "--task", "folding", "--count", "2", "--particles", "200", "-o", goals],
                   check=True, capture_output=True)
    serial = tmp_path / "serial"
    subprocess.run([cli, "eval", "--method", "trajopt", "--task", "folding", "--goals", goals, "-o", serial,
                    *EVAL_ARGS], check=True, capture_output=True)
    want = json.loads((serial / "eval_trajopt_folding.json").read_text())

    s = sweep.sweep(["folding"], ["trajopt"], 2, root, cli=str(cli), eval_args=EVAL_ARGS, log=lambda _: None)
    assert sorted((d["goal"], d["resumed"]) for d in s["finished"]) == [(0, False), (1, False)]
    got = json.loads((root / "eval" / "eval_trajopt_folding.json").read_text())
    assert got["normalized_improvement"] == want["normalized_improvement"]  # the numbers, bit for bit
    assert without_wall_times(got, root / "eval") == without_wall_times(want, serial)
    assert s["merged"]["trajopt_folding"]["normalized_improvement"] == want["normalized_improvement"]
    for k in range(2):
        a = dd.load_trajectory(root / "eval" / f"trajopt_folding_{k:02d}.npz")
        b = dd.load_trajectory(serial / f"trajopt_folding_{k:02d}.npz")
        assert np.array_equal(a["actions"], b["actions"]) and np.array_equal(a["final_x"], b["final_x"])

    # Killed after goal 0: goal 1's outcome and the merge are gone; the rerun redoes only goal 1.
    (root / "eval" / "trajopt_folding_01.json").unlink()
    (root / "eval" / "eval_trajopt_folding.json").unlink()
    s = sweep.sweep(["folding"], ["trajopt"], 2, root, cli=str(cli), eval_args=EVAL_ARGS, log=lambda _: None)
    assert sorted((d["goal"], d["resumed"]) for d in s["finished"]) == [(0, True), (1, False)]
    again = json.loads((root / "eval" / "eval_trajopt_folding.json").read_text())
    assert without_wall_times(again, root / "eval") == without_wall_times(want, serial)
    assert json.loads((root / "sweep.json").read_text())["merged"] == s["merged"]


def test_the_command_line_refuses_an_unknown_method(capsys):
    with pytest.raises(SystemExit):
        sweep.main(["--tasks", "folding", "--methods", "ppo", "-o", "/nonexistent"])
    assert "unknown method 'ppo'" in capsys.readouterr().err


def test_a_goal_task_writes_missing_goal_files_from_its_inputs(cli, tmp_path):
    # As on a node without a shared file system: the goals' files are not there, only in the task's
    # inputs (as the driver read them); the task writes them at the same paths, then evaluates.
    goals = tmp_path / "goals"
    subprocess.run([cli, "goals", "--task", "folding", "--count", "1", "--particles", "16", "-o", goals],
                   check=True, capture_output=True)
    files = [goals / "goals.json", goals / "folding_front_goal_00.ply"]
    inputs = {str(f): f.read_bytes() for f in files}
    for f in files:
        f.unlink()
    r = sweep.run_goal(str(cli), "folding", "trajopt", 0, str(goals), str(tmp_path / "eval"),
                       ["--particles", "16", "--steps", "2", "--refine-iterations", "1",
                        "--refine-particles", "16", "--loss-points", "16"], 1, inputs)
    assert all(f.read_bytes() == inputs[str(f)] for f in files)
    assert not r["resumed"] and sorted(pathlib.Path(p).name for p in r["files"]) == [
        "trajopt_folding_00.json", "trajopt_folding_00.npz"]
    assert not (tmp_path / "eval" / "eval_trajopt_folding.json").exists()  # one goal: no merge

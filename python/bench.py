"""Environment steps per second through Python against the native CLI, for the same scene.

    python python/bench.py [--task folding] [--steps 20] [--rounds 3] [--cli target/release/dexdeform]

The scene of `dexdeform bench env`: the task's full scene and a reduced one (2,000 particles per
object), the last hand's base moving down (action[dim − 5] = −0.5), 2 warm-up steps, then `--steps`
timed steps. Three Python figures per scene: `dexdeform.Env.step` with no goal (what the native bench
times), the same with the goal and the reward's Sinkhorn score (1,000 points, the core's default),
and the Gymnasium environment's `step` (reward on 500 points and the observation). With `--cli`, the
native bench runs between the Python rounds (alternating, so that both see the same host load); each
figure is the best round. Prints one JSON object per line.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time

import numpy as np

import dexdeform as dd


def scene_action(dim: int, fixed_base: bool) -> np.ndarray:
    a = np.zeros(dim, dtype=np.float32)
    if not fixed_base:
        a[dim - 5] = -0.5
    return a


def time_steps(step, action: np.ndarray, steps: int) -> float:
    """Milliseconds per call of `step(action)` over `steps` calls, after 2 warm-up calls."""
    for _ in range(2):
        step(action)
    t0 = time.perf_counter()
    for _ in range(steps):
        step(action)
    return (time.perf_counter() - t0) * 1e3 / steps


def python_round(task: str, per_object, steps: int) -> dict:
    fixed = task == "flip"
    env = dd.Env(task, particles_per_object=per_object)
    a = scene_action(env.action_dim, fixed)
    out = {"core_no_goal": time_steps(env.step, a, steps)}
    env = dd.Env(task, particles_per_object=per_object)
    env.set_goal(env.intended_goal())
    out["core_reward"] = time_steps(env.step, a, steps)
    g = dd.envs.DexDeformEnv(task, particles_per_object=per_object)
    g.reset(seed=0)
    out["gym"] = time_steps(g.step, a, steps)
    return out


def native_round(cli: str, task: str, steps: int) -> dict:
    r = subprocess.run([cli, "bench", "env", "--json", "--task", task, "--steps", str(steps)],
                       check=True, capture_output=True, text=True)
    rows = [json.loads(line) for line in r.stdout.splitlines() if line.startswith("{")]
    return {row["scene"]: row["ms_per_env_step"] for row in rows}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="folding")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--cli", default=None, help="the dexdeform binary (release) to compare against")
    p.add_argument("--scenes", default="reduced,full")
    a = p.parse_args()
    scenes = {"full": None, "reduced": 2000}
    best: dict = {}
    for _ in range(a.rounds):
        for scene in a.scenes.split(","):
            for k, ms in python_round(a.task, scenes[scene], a.steps).items():
                best[(scene, k)] = min(ms, best.get((scene, k), float("inf")))
        if a.cli:
            for scene, ms in native_round(a.cli, a.task, a.steps).items():
                best[(scene, "native")] = min(ms, best.get((scene, "native"), float("inf")))
    for (scene, k), ms in sorted(best.items()):
        row = {"bench": "env", "task": a.task, "scene": scene, "path": k, "ms_per_env_step": round(ms, 3),
               "env_steps_per_s": round(1e3 / ms, 2), "steps": a.steps, "rounds": a.rounds}
        native = best.get((scene, "native"))
        if native and k != "native":
            row["fraction_of_native"] = round(native / ms, 3)
        print(json.dumps(row))


if __name__ == "__main__":
    main()

"""Evaluation sweeps on Ray: a grid of (task, method, goal) evaluations of ``dexdeform eval``, one Ray
task per goal, on a local Ray instance (default) or a cluster (``--address``).

    python -m dexdeform.sweep --tasks folding,bun --methods trajopt,trajopt-contact --goals 5 \\
        -o out/sweep [--address auto] [--workers 2] [-- EVAL ARGS...]

What it does:

1. For each task, the evaluation goals: ``dexdeform goals --task T --count G`` into
   ``OUT/goals/T/`` (skipped when ``goals.json`` is there), on the driver.
2. For each (task, method, goal k), a Ray task runs ``dexdeform eval --method M --task T --goals
   OUT/goals/T --goal k -o OUT/eval [EVAL ARGS]``: the CLI's own evaluation of that one goal. It
   writes the goal's outcome ``M_T_kk.json`` and trajectory ``M_T_kk.npz`` atomically (the CLI's
   ``write_atomic``), keyed by the goal file's content and the settings; the files come back to the
   driver with the result, which writes them (atomically) where the CLI would, so a cluster without
   a shared file system works too. ``OUT/sweep.json`` (atomic) lists what has finished, as it finishes (``wall_s``: since the
   start; ``tasks_wall_s``: since the tasks were submitted, without Ray's start-up).
3. For each (task, method) once its goals are done, the merge: ``dexdeform eval`` without ``--goal`` on
   the same folder, on the driver, which resumes every goal from its file and writes
   ``eval_M_T.json`` / ``.md`` exactly as a serial run does.

A killed sweep resumes: run the same command again; goals whose files are there with the same key
are not recomputed (the CLI checks the key), the rest are. The merged JSON equals a serial
``dexdeform eval`` with the same arguments bit for bit, except the wall times (``wall_s`` of each
outcome and the total, ``wall_s_this_run``) and, if the serial run wrote elsewhere, the
``trajectory`` paths.

Every task's process runs with ``RAYON_NUM_THREADS`` = its CPUs (``--cpus-per-task``, default 1):
the core gives the same bits on any number of threads. The CLI binary must be on every node at
``--cli`` (default ``$DEXDEFORM_CLI``, else ``target/release`` or ``target/debug`` of this checkout,
else ``dexdeform`` on ``PATH``); so must any path in EVAL ARGS (``--demos``, ``--model``).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple

REPO = pathlib.Path(__file__).resolve().parents[2]

#: Methods of ``dexdeform eval`` (``--method``).
METHODS = ("dexdeform", "skill-only", "nn-trajopt", "trajopt", "trajopt-contact", "bc")


def write_atomic(path: pathlib.Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def default_cli() -> str:
    """``$DEXDEFORM_CLI``, else the checkout's ``target/release`` or ``target/debug`` build, else
    ``dexdeform`` on ``PATH``."""
    given = os.environ.get("DEXDEFORM_CLI")
    if given:
        return given
    for p in ("release", "debug"):
        c = REPO / "target" / p / "dexdeform"
        if os.access(c, os.X_OK):
            return str(c)
    found = shutil.which("dexdeform")
    if found:
        return found
    raise SystemExit("no dexdeform CLI: pass --cli, set DEXDEFORM_CLI, or cargo build -p dexdeform")


def make_goals(cli: str, task: str, count: int, particles: Optional[int], out: pathlib.Path,
               variant: Optional[str] = None) -> List[Dict[str, Any]]:
    """The task's evaluation goals in ``out`` (``dexdeform goals``; kept when ``goals.json`` exists)."""
    index = out / "goals.json"
    if not index.exists():
        cmd = [cli, "goals", "--task", task, "--count", str(count), "-o", str(out)]
        if variant:
            cmd += ["--variant", variant]
        if particles is not None:
            cmd += ["--particles", str(particles)]
        subprocess.run(cmd, check=True, capture_output=True, text=True)
    return json.loads(index.read_text())


def eval_command(cli: str, task: str, method: str, goals: pathlib.Path, out: pathlib.Path,
                 eval_args: Sequence[str], goal: Optional[int]) -> List[str]:
    """The ``dexdeform eval`` command line of one goal (``goal``) or of the merge (``None``)."""
    cmd = [cli, "eval", "--method", method, "--task", task, "--goals", str(goals), "-o", str(out)]
    if goal is not None:
        cmd += ["--goal", str(goal)]
    return cmd + list(eval_args)


def goal_files(out: pathlib.Path, task: str, method: str, goal: int) -> List[pathlib.Path]:
    """The files ``dexdeform eval`` writes for one goal."""
    stem = f"{method}_{task}_{goal:02d}"
    return [out / f"{stem}.json", out / f"{stem}.npz"]


def run_goal(cli: str, task: str, method: str, goal: int, goals_dir: str, out_dir: str,
             eval_args: Sequence[str], threads: int,
             inputs: Dict[str, bytes]) -> Dict[str, Any]:
    """One goal's evaluation (the body of a Ray task): writes ``inputs`` (the goals' files, by path)
    where they are missing or differ, runs ``dexdeform eval --goal``, and returns its outcome, its
    files' bytes by path, whether it was resumed, and the seconds it took."""
    for p, data in inputs.items():
        path = pathlib.Path(p)
        if not path.exists() or path.read_bytes() != data:
            write_atomic(path, data)
    goals, out = pathlib.Path(goals_dir), pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, RAYON_NUM_THREADS=str(threads))
    t0 = time.monotonic()
    r = subprocess.run(eval_command(cli, task, method, goals, out, eval_args, goal),
                       capture_output=True, text=True, env=env)
    wall = time.monotonic() - t0
    if r.returncode != 0:
        raise RuntimeError(f"dexdeform eval {task}/{method} goal {goal} failed ({r.returncode}):\n"
                           f"{r.stderr[-4000:]}")
    outcome, trajectory = goal_files(out, task, method, goal)
    record = json.loads(outcome.read_bytes())
    files = {str(f): f.read_bytes() for f in (outcome, trajectory) if f.exists()}
    return {
        "task": task, "method": method, "goal": goal,
        "normalized_improvement": record["outcome"]["score"]["normalized_improvement"],
        "resumed": "already done" in r.stderr,
        "wall_s": wall, "host": os.uname().nodename, "files": files,
    }


def merge(cli: str, task: str, method: str, goals: pathlib.Path, out: pathlib.Path,
          eval_args: Sequence[str]) -> Dict[str, Any]:
    """``dexdeform eval`` without ``--goal``: resumes every goal from its file and writes the merged
    ``eval_<method>_<task>.json`` (returned) and ``.md``."""
    r = subprocess.run(eval_command(cli, task, method, goals, out, eval_args, None),
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"merging {task}/{method} failed ({r.returncode}):\n{r.stderr[-4000:]}")
    return json.loads((out / f"eval_{method}_{task}.json").read_text())


def sweep(tasks: Sequence[str], methods: Sequence[str], goals: int, out: pathlib.Path, *,
          cli: Optional[str] = None, address: Optional[str] = None, workers: Optional[int] = None,
          cpus_per_task: int = 1, goal_particles: Optional[int] = None,
          eval_args: Sequence[str] = (), log=print) -> Dict[str, Any]:
    """Run the grid on Ray and merge; returns the summary also written to ``out/sweep.json``."""
    import ray

    cli = cli or default_cli()
    out = out.resolve()
    eval_dir = out / "eval"
    eval_dir.mkdir(parents=True, exist_ok=True)
    t_start = time.monotonic()
    goal_dirs: Dict[str, pathlib.Path] = {}
    inputs: Dict[str, Dict[str, bytes]] = {}
    counts: Dict[str, int] = {}
    for task in tasks:
        d = out / "goals" / task
        lst = make_goals(cli, task, goals, goal_particles, d)
        goal_dirs[task] = d
        counts[task] = len(lst)
        files = [d / "goals.json"] + [pathlib.Path(g["file"]) for g in lst]
        inputs[task] = {str(f.resolve() if not f.is_absolute() else f): f.read_bytes() for f in files}
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=(workers or os.cpu_count() or 1) * cpus_per_task,
                     include_dashboard=False, log_to_driver=False)
    remote = ray.remote(num_cpus=cpus_per_task, max_retries=2)(run_goal)
    t_submit = time.monotonic()
    pending = {}
    for task in tasks:
        inp = ray.put(inputs[task])
        for method in methods:
            for k in range(counts[task]):
                ref = remote.remote(cli, task, method, k, str(goal_dirs[task]), str(eval_dir),
                                    list(eval_args), cpus_per_task, inp)
                pending[ref] = (task, method, k)
    status_path = out / "sweep.json"
    done: List[Dict[str, Any]] = []
    left = {(t, m): counts[t] for t in tasks for m in methods}
    merged: Dict[str, Any] = {}

    def record() -> Dict[str, Any]:
        s = {
            "tasks": list(tasks), "methods": list(methods), "goals": counts,
            "eval_args": list(eval_args), "cli": cli, "cpus_per_task": cpus_per_task,
            "finished": sorted(done, key=lambda d: (d["task"], d["method"], d["goal"])),
            "merged": merged, "wall_s": time.monotonic() - t_start,
            "tasks_wall_s": time.monotonic() - t_submit,
        }
        write_atomic(status_path, json.dumps(s, indent=2).encode())
        return s

    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        for ref in ready:
            task, method, k = pending.pop(ref)
            res = ray.get(ref)
            for p, data in res.pop("files").items():  # where the CLI would have written them
                path = pathlib.Path(p)
                if not path.exists() or path.read_bytes() != data:
                    write_atomic(path, data)
            done.append(res)
            log(f"{task}/{method} goal {k}: normalized improvement "
                f"{res['normalized_improvement']:.4f} ({'resumed' if res['resumed'] else 'ran'}, "
                f"{res['wall_s']:.1f} s on {res['host']})")
            left[(task, method)] -= 1
            if left[(task, method)] == 0:
                m = merge(cli, task, method, goal_dirs[task], eval_dir, eval_args)
                merged[f"{method}_{task}"] = {
                    "file": str(eval_dir / f"eval_{method}_{task}.json"),
                    "normalized_improvement": m["normalized_improvement"],
                }
                log(f"{task}/{method}: merged, mean {m['normalized_improvement']['mean']:.4f}")
            record()
    return record()


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra: List[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1:]
    ap = argparse.ArgumentParser(
        prog="python -m dexdeform.sweep",
        description="A grid of dexdeform eval runs (task × method × goal) as Ray tasks; "
                    "arguments after -- go to every dexdeform eval.")
    ap.add_argument("--tasks", required=True, help="comma-separated tasks (folding,rope,…)")
    ap.add_argument("--methods", default="trajopt", help=f"comma-separated, of {', '.join(METHODS)}")
    ap.add_argument("--goals", type=int, default=5, help="goals per task (dexdeform goals --count)")
    ap.add_argument("--goal-particles", type=int, default=None,
                    help="particles per object of the goals (default: the task's)")
    ap.add_argument("-o", "--output", required=True, type=pathlib.Path)
    ap.add_argument("--address", default=None,
                    help="Ray cluster address (e.g. auto, or ray://head:10001); default: a local instance")
    ap.add_argument("--workers", type=int, default=None,
                    help="local instance only: concurrent tasks (default: the CPU count)")
    ap.add_argument("--cpus-per-task", type=int, default=1,
                    help="CPUs (and RAYON_NUM_THREADS) of each task (default 1)")
    ap.add_argument("--cli", default=None, help="the dexdeform binary (on every node)")
    a = ap.parse_args(argv)
    methods = [m for m in a.methods.split(",") if m]
    for m in methods:
        if m not in METHODS:
            ap.error(f"--methods: unknown method {m!r} (of {', '.join(METHODS)})")
    s = sweep([t for t in a.tasks.split(",") if t], methods, a.goals, a.output, cli=a.cli,
              address=a.address, workers=a.workers, cpus_per_task=a.cpus_per_task,
              goal_particles=a.goal_particles, eval_args=extra)
    print(json.dumps(s["merged"], indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Gymnasium environments over the core's tasks: ``dexdeform/Folding-front-v0`` … ``dexdeform/Flip-v0``.

Each environment is a :class:`dexdeform.Env` (the Rust core) behind Gymnasium's API:

* **observation** — a goal-conditioned point cloud of a fixed number of points, ``(N, 4)`` float32,
  rows ``[x, y, z, label]`` in metres: ``object_points`` particles of the scene (a seeded subsample,
  fixed for the episode; label ``1 + object id``), ``hand_points`` points on each hand's collider
  surfaces (label ``3 + hand index``), then ``goal_points`` points of the goal shape (label ``0``).
  ``N = object_points + hand_points · hands + goal_points``. Coordinates are clipped to
  ``[-1, 2]`` (the simulation domain is ``[0, 1]³``; only a hand driven far away leaves it).
* **action** — ``Box(-1, 1, (action_dim,), float32)``: 26 values per free hand (Flip: 20, fixed base).
* **reward** — the decrease of the Sinkhorn distance to the goal during the step,
  ``r_t = d_{t-1} − d_t``, with ``d`` the core's score (debiased Sinkhorn divergence, geomloss's
  ``p=1, blur=1e-4``) on seeded subsamples of ``score_points`` points of the particles and of the
  goal (the same subsamples every step). The rewards of an episode sum to ``d_0 − d_T``.
* **episode end** — ``truncated=True`` at the task's horizon (250 steps; Wrap and Flip 500), which is
  a time limit, not a terminal state; ``terminated`` is always ``False``.
* **goal** — by default the task's own: the shape its scripted demonstrator intends, computed from
  each episode's initial particles. Or pass ``goal=`` an ``(m, 3)`` array, a ``.ply`` path, or a
  trajectory ``.npz`` path (its final particles), or ``reset(options={"goal": ...})`` per episode.
* **seeding** — ``reset(seed=s)`` samples the scene's particles with seed ``s`` (the CLI's scene of
  seed ``s``) and draws the observation's subsamples from ``np_random``; ``reset()`` without a seed
  draws the scene seed from ``np_random``.

``particles_per_object`` defaults to 1,000 (the tasks have 10,000 per object; mass per particle is
fixed, so a lighter scene); pass ``None`` for the task's counts.
"""

from __future__ import annotations

import os
from typing import Any, Optional

import numpy as np

try:
    import gymnasium as gym
    from gymnasium import spaces
except ImportError as e:  # pragma: no cover - gymnasium is an optional dependency
    raise ImportError("dexdeform.envs needs gymnasium: pip install gymnasium") from e

from . import _core

#: Label of goal points in the observation's fourth channel.
LABEL_GOAL = 0.0
#: Label of object particles: ``LABEL_OBJECT + object id``.
LABEL_OBJECT = 1.0
#: Label of hand surface points: ``LABEL_HAND + hand index``.
LABEL_HAND = 3.0
#: Bounds of the observation's coordinates (metres); the simulation domain is ``[0, 1]³``.
COORD_LOW, COORD_HIGH = -1.0, 2.0
#: Default particles per object of the Gymnasium environments (the tasks' own: 10,000).
DEFAULT_PARTICLES = 1000


def env_id(task: str, variant: str) -> str:
    """The registered id of ``task``/``variant``: ``dexdeform/Folding-front-v0``, ``dexdeform/Rope-v0``."""
    name = task.capitalize() + ("" if variant == "default" else f"-{variant}")
    return f"dexdeform/{name}-v0"


def load_goal(goal: Any) -> np.ndarray:
    """A goal as ``(m, 3)`` float32 points: an array-like, a ``.ply`` path, or a trajectory ``.npz``
    path (its final particles, ``final_x``)."""
    if isinstance(goal, (str, os.PathLike)):
        path = os.fspath(goal)
        if path.endswith(".ply"):
            return _core.read_ply(path)[0]
        if path.endswith(".npz"):
            return _core.read_trajectory(path)["final_x"]
        raise ValueError(f"goal: {path}: expected a .ply cloud or a trajectory .npz")
    g = np.ascontiguousarray(goal, dtype=np.float32)
    if g.ndim != 2 or g.shape[1] != 3 or g.shape[0] == 0:
        raise ValueError(f"goal: expected an (m, 3) array of points, got shape {g.shape}")
    return g


def _pick(rng: np.random.Generator, n: int, k: int) -> np.ndarray:
    """``k`` indices of ``0..n``: without replacement when ``n >= k``, else every index and the rest drawn."""
    if n >= k:
        return np.sort(rng.choice(n, size=k, replace=False))
    return np.concatenate([np.arange(n), rng.choice(n, size=k - n, replace=True)])


class DexDeformEnv(gym.Env):
    """A DexDeform task as a goal-conditioned Gymnasium environment (see the module's docstring).

    Args:
        task: ``folding``, ``rope``, ``bun``, ``dumpling``, ``wrap`` or ``flip``.
        variant: the task's variant (Folding: ``front``, ``back``, ``left``, ``right``); ``None``: the first.
        particles_per_object: particles per object (default 1,000; ``None``: the task's 10,000).
        goal: ``None`` (the task's intended shape), an ``(m, 3)`` array, a ``.ply`` or trajectory ``.npz`` path.
        object_points, hand_points, goal_points: points of the observation (hand points per hand).
        score_points: points per cloud of the reward's Sinkhorn score (0: all particles and goal points).
        render_mode: ``None`` or ``"rgb_array"`` (the core's software renderer).
        render_size: ``(width, height)`` of renders.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        task: str = "folding",
        variant: Optional[str] = None,
        particles_per_object: Optional[int] = DEFAULT_PARTICLES,
        goal: Any = None,
        object_points: int = 512,
        hand_points: int = 64,
        goal_points: int = 512,
        score_points: int = 500,
        render_mode: Optional[str] = None,
        render_size: tuple = (320, 240),
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r}: expected None or 'rgb_array'")
        for name, v in (("object_points", object_points), ("goal_points", goal_points)):
            if v < 1:
                raise ValueError(f"{name} = {v}: expected at least 1 point")
        if hand_points < 0:
            raise ValueError(f"hand_points = {hand_points}: expected 0 or more points per hand")
        self.core = _core.Env(task, variant, particles_per_object, 0, score_points)
        self.task, self.variant = self.core.task, self.core.variant
        self.render_mode = render_mode
        self.render_size = (int(render_size[0]), int(render_size[1]))
        self.object_points, self.hand_points, self.goal_points = object_points, hand_points, goal_points
        self._fixed_goal = None if goal is None else load_goal(goal)
        self._goal: Optional[np.ndarray] = self._fixed_goal
        self._objects = self.core.objects()
        hands = self.core.hand_count
        n = object_points + hand_points * hands + goal_points
        low = np.full((n, 4), COORD_LOW, dtype=np.float32)
        high = np.full((n, 4), COORD_HIGH, dtype=np.float32)
        low[:, 3], high[:, 3] = LABEL_GOAL, LABEL_HAND + hands - 1
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (self.core.action_dim,), dtype=np.float32)
        self.horizon = self.core.horizon
        self._obs = np.zeros((n, 4), dtype=np.float32)
        self._hand_labels = np.repeat(LABEL_HAND + np.arange(hands, dtype=np.float32), hand_points)
        self._scene_seed = 0
        self._d0 = 0.0
        self._distance = 0.0

    # -- Gymnasium API -------------------------------------------------------------------------

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        super().reset(seed=seed)
        if options and "goal" in options:
            self._fixed_goal = load_goal(options["goal"])
        scene_seed = int(seed) if seed is not None else int(self.np_random.integers(0, 2**32))
        self._scene_seed = scene_seed
        self.core.set_goal(None)  # no score of the old goal against the new scene
        self.core.reset(scene_seed)
        goal = self._fixed_goal if self._fixed_goal is not None else self.core.intended_goal()
        self.core.set_goal(goal)
        self._goal = goal
        self._d0 = self._distance = self.core.score()
        self._object_idx = _pick(self.np_random, self.core.particle_count, self.object_points)
        goal_idx = _pick(self.np_random, len(goal), self.goal_points)
        g0 = self.object_points + len(self._hand_labels)
        self._obs[g0:, :3] = np.clip(goal[goal_idx], COORD_LOW, COORD_HIGH)
        self._obs[: self.object_points, 3] = LABEL_OBJECT + self._objects[self._object_idx]
        self._obs[self.object_points : g0, 3] = self._hand_labels
        return self._observe(), self._info()

    def step(self, action):
        reward, done = self.core.step(np.asarray(action, dtype=np.float32))
        self._distance -= reward
        info = self._info()
        if done:
            info["normalized_improvement"] = (
                max(0.0, (self._d0 - self._distance) / self._d0) if self._d0 > 0 else 0.0
            )
        return self._observe(), float(reward), False, bool(done), info

    def render(self):
        if self.render_mode == "rgb_array":
            return self.core.render(*self.render_size)
        return None

    def close(self):
        pass

    # -- helpers -------------------------------------------------------------------------------

    @property
    def goal(self) -> Optional[np.ndarray]:
        """The current episode's goal, ``(m, 3)`` float32 (before the first reset: the fixed goal or ``None``)."""
        return self._goal

    def _info(self) -> dict:
        return {
            "distance": self._distance,
            "step": self.core.step_index,
            "scene_seed": self._scene_seed,
        }

    def _observe(self) -> np.ndarray:
        obs = self._obs
        k = self.object_points
        obs[:k, :3] = self.core.particles()[self._object_idx]
        if self.hand_points > 0:
            # The core drops surface points covered by another collider, so the count varies:
            # ask for twice as many and keep the first `hand_points` of each hand (repeating if short).
            pts, labels = self.core.observe(2 * self.hand_points, self._scene_seed)
            hand_pts = pts[self.core.particle_count :]
            hand_lab = labels[self.core.particle_count :]
            for h in range(self.core.hand_count):
                p = hand_pts[hand_lab == _core.HAND_LABEL + h]
                rows = slice(k + h * self.hand_points, k + (h + 1) * self.hand_points)
                obs[rows, :3] = np.resize(p, (self.hand_points, 3)) if len(p) else 0.0
        np.clip(obs[:, :3], COORD_LOW, COORD_HIGH, out=obs[:, :3])
        return obs.copy()


ENV_IDS: list = []


def register() -> list:
    """Register every task and variant with Gymnasium (done on ``import dexdeform``); returns the ids."""
    if ENV_IDS:
        return ENV_IDS
    for task, variants in _core.tasks():
        horizon = _core.task_info(task)["horizon"]
        for variant in variants:
            i = env_id(task, variant)
            if i not in gym.registry:
                gym.register(
                    id=i,
                    entry_point="dexdeform.envs:DexDeformEnv",
                    kwargs={"task": task, "variant": variant},
                    max_episode_steps=horizon,
                )
            ENV_IDS.append(i)
    return ENV_IDS

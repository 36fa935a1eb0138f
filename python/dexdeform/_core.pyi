"""Type stubs of ``dexdeform._core``, the Rust extension (PyO3). Arrays are numpy arrays; points are
``(n, 3)`` float32 in metres. Every function raises ``ValueError`` with the core's message on bad input."""

import os
from typing import Any, Dict, List, Optional, Tuple, Union

import numpy as np
import numpy.typing as npt

__version__: str
#: Label of hand points in :meth:`Env.observe`: ``HAND_LABEL + hand index`` (objects use their id).
HAND_LABEL: int

_Points = npt.NDArray[np.float32]
_ArrayLike = Union[npt.ArrayLike, _Points]
_Path = Union[str, "os.PathLike[str]"]

class EnvState:
    """A saved episode state (particles, hands, step index) for :meth:`Env.set_state`."""

    @property
    def step_index(self) -> int: ...
    def particles(self) -> _Points: ...

class Env:
    """A DexDeform task on the 64³ MLS-MPM grid with its Shadow hand(s): the core's environment.

    ``task``: ``folding, rope, bun, dumpling, wrap, flip``; ``variant``: the task's (``None``: the
    first); ``particles_per_object``: ``None`` keeps the task's counts; ``score_points``: points per
    cloud of the reward's Sinkhorn score (0 = all). Reset with ``seed``.
    """

    def __init__(
        self,
        task: str,
        variant: Optional[str] = None,
        particles_per_object: Optional[int] = None,
        seed: int = 0,
        score_points: int = 1000,
    ) -> None: ...
    def reset(self, seed: Optional[int] = None) -> None:
        """New episode with particles sampled from ``seed`` (``None``: the last seed); keeps the goal."""
    def step(self, action: _ArrayLike) -> Tuple[float, bool]:
        """One step; returns ``(reward, done)``: the Sinkhorn score's decrease (0 without a goal) and
        whether the horizon is reached. Releases the GIL."""
    def step_many(self, actions: _ArrayLike) -> npt.NDArray[np.float64]:
        """``(k, action_dim)`` actions stepped in order; returns the ``k`` rewards."""
    def particles(self) -> _Points:
        """Particle positions now (a copy)."""
    def velocities(self) -> _Points:
        """Particle velocities now, m/s (a copy)."""
    def initial_particles(self) -> _Points:
        """Particle positions at the last reset."""
    def objects(self) -> npt.NDArray[np.uint8]:
        """Object id per particle."""
    def observe(self, hand_points: int = 0, seed: int = 0) -> Tuple[_Points, npt.NDArray[np.uint8]]:
        """Every particle (label = object id) and up to ``hand_points`` surface points per hand
        (label = ``HAND_LABEL + hand``; points covered by another collider are dropped)."""
    def observe_partial(self, resolution: int = 64) -> Tuple[_Points, npt.NDArray[np.uint8]]:
        """What four virtual depth cameras around the table see, ``resolution²`` pixels each."""
    def set_goal(self, goal: Optional[_ArrayLike]) -> None:
        """Set the ``(m, 3)`` goal of the reward and :meth:`score`; ``None`` clears it."""
    def goal(self) -> Optional[_Points]: ...
    def intended_goal(self) -> _Points:
        """The shape the task's scripted demonstrator intends, from the last reset's particles."""
    def score(self) -> float:
        """Sinkhorn score of the particles against the goal (0.0 without a goal)."""
    def episode_gradient(
        self,
        actions: _ArrayLike,
        goal: Optional[_ArrayLike] = None,
        loss: str = "sinkhorn",
        points: int = 3000,
        contact: float = 1.0,
    ) -> Tuple[float, npt.NDArray[np.float32]]:
        """``(loss, dloss/dactions)`` of running ``actions`` ``(k, action_dim)`` from the current state
        toward ``goal`` (``None``: the set goal) through the differentiable simulator: ``dexdeform
        trajopt``'s objective (``loss`` ``"sinkhorn"`` on ``points``-point subsamples or ``"shape"``,
        plus ``contact`` × the fingertip gap). The gradient has the actions' shape; the episode is
        left as it was."""
    def get_state(self) -> EnvState: ...
    def set_state(self, state: EnvState) -> None: ...
    def collider_poses(self) -> npt.NDArray[np.float32]:
        """``(19 · hands, 7)``: each hand collider's position and quaternion ``xyzw``."""
    def render(self, width: int = 320, height: int = 240) -> npt.NDArray[np.uint8]:
        """``(height, width, 3)`` RGB software render from the CLI's camera for the task."""
    @property
    def task(self) -> str: ...
    @property
    def variant(self) -> str: ...
    @property
    def seed(self) -> int: ...
    @property
    def action_dim(self) -> int: ...
    @property
    def horizon(self) -> int: ...
    @property
    def step_index(self) -> int: ...
    @property
    def particle_count(self) -> int: ...
    @property
    def object_count(self) -> int: ...
    @property
    def hand_count(self) -> int: ...

def sinkhorn(a: _ArrayLike, b: _ArrayLike, points: int = 0, blur: float = 1e-4, scaling: float = 0.5) -> float:
    """Debiased Sinkhorn divergence between two clouds (seeded subsamples of ``points`` each; 0 = all)."""

def tasks() -> List[Tuple[str, List[str]]]:
    """Every task with its variants, in the paper's table order."""

def task_info(task: str) -> Dict[str, Any]:
    """``action_dim``, ``horizon``, ``hands``, ``objects``, ``particles`` (per object), ``variants``."""

def read_trajectory(path: _Path) -> Dict[str, Any]:
    """A validated trajectory ``.npz`` as arrays, ``meta`` as a JSON string."""

def read_ply(path: _Path) -> Tuple[_Points, Optional[npt.NDArray[np.uint8]]]:
    """A ``.ply`` cloud: points and, if present, labels."""

def write_ply(path: _Path, points: _ArrayLike, labels: Optional[List[int]] = None) -> None:
    """Write a binary ``.ply`` atomically."""

def set_num_threads(n: int) -> None:
    """Worker threads of the simulator's kernels; call once before building an environment."""

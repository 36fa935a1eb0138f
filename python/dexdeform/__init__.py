"""dexdeform: DexDeform's six dexterous deformable-object tasks from Python, over the dexdeform-rs core.

* :class:`Env` — the core's environment (the Rust ``dexdeform_core::task::Env`` on the 64³ grid):
  ``reset(seed)``, ``step(action) -> (reward, done)``, particles and point-cloud observations as numpy
  arrays, goals, the score, saved states, software renders. The GIL is released while it simulates.
* :func:`sinkhorn` — the task's score (debiased Sinkhorn divergence, geomloss's ``p=1, blur=1e-4``).
* :func:`load_trajectory`, :func:`read_ply`, :func:`write_ply` — the project's file formats.
* :meth:`Env.episode_gradient` — an episode's loss and dloss/dactions through the differentiable
  simulator (the objective of ``dexdeform trajopt``).
* :mod:`dexdeform.sweep` — ``dexdeform eval`` grids (task × method × goal) as Ray tasks
  (``python -m dexdeform.sweep``).
* Gymnasium environments ``dexdeform/Folding-front-v0`` … ``dexdeform/Flip-v0`` (registered on import
  when gymnasium is installed; see :mod:`dexdeform.envs`).

Errors of the core (an unknown task, a NaN action, a simulation failure) raise ``ValueError`` with
the core's message.
"""

from __future__ import annotations

import json
import os
from typing import Any, Dict, Union

from ._core import (
    HAND_LABEL,
    Env,
    EnvState,
    __version__,
    read_ply,
    read_trajectory,
    set_num_threads,
    sinkhorn,
    task_info,
    tasks,
    write_ply,
)


def load_trajectory(path: Union[str, "os.PathLike[str]"]) -> Dict[str, Any]:
    """Read and validate a trajectory ``.npz``: :func:`read_trajectory`'s arrays, with ``meta`` parsed
    from its JSON into a dict (``task``, ``variant``, ``seed``, ``source``, ``parameters``, …)."""
    t = read_trajectory(os.fspath(path))
    t["meta"] = json.loads(t["meta"])
    return t


try:  # the Gymnasium environments need gymnasium (an optional dependency)
    from .envs import ENV_IDS, DexDeformEnv, register

    register()
except ImportError:  # pragma: no cover
    ENV_IDS = []

__all__ = [
    "HAND_LABEL",
    "ENV_IDS",
    "Env",
    "EnvState",
    "__version__",
    "load_trajectory",
    "read_ply",
    "read_trajectory",
    "set_num_threads",
    "sinkhorn",
    "task_info",
    "tasks",
    "write_ply",
]

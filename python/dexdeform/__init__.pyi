from typing import Any, Dict, List, Union
import os

from ._core import (
    HAND_LABEL as HAND_LABEL,
    Env as Env,
    EnvState as EnvState,
    __version__ as __version__,
    read_ply as read_ply,
    read_trajectory as read_trajectory,
    set_num_threads as set_num_threads,
    sinkhorn as sinkhorn,
    task_info as task_info,
    tasks as tasks,
    write_ply as write_ply,
)
from .envs import DexDeformEnv as DexDeformEnv

ENV_IDS: List[str]

def load_trajectory(path: Union[str, "os.PathLike[str]"]) -> Dict[str, Any]: ...

"""skyfleet for Python: PettingZoo's ParallelEnv and a batched env on
skyfleet's Rust AAM world, over iceoryx2 shared memory (docs/protocol.md).

    env = skyfleet.parallel_env(preset="train-oneshot", seed=0)
    venv = skyfleet.vector_env(num_worlds=64, preset="train-oneshot")
"""

from .errors import ActionError, ConfigError, DaemonError, SkyfleetError
from .parallel import SkyfleetParallelEnv, parallel_env
from .policies import greedy, greedy_batch, random_batch
from .vector import Batch, VectorEnv, vector_env

__all__ = [
    "ActionError", "Batch", "ConfigError", "DaemonError", "SkyfleetError", "SkyfleetParallelEnv",
    "VectorEnv", "greedy", "greedy_batch", "parallel_env", "random_batch", "vector_env",
]

"""sb3-incrl: incremental tabular reinforcement learning for dynamic environments.

Importing the package registers its gymnasium environments (``sb3_incrl/Maze-v0`` ...).
"""

from sb3_incrl import envs  # noqa: F401  (registers the environments)
from sb3_incrl.algorithm import TabularQ
from sb3_incrl.callbacks import IncrementalAdapt
from sb3_incrl.env_model import EnvModel
from sb3_incrl.planners import PRQL, DynaQ, DynaQPlus, PrioritizedSweepingQ
from sb3_incrl.policy import TabularPolicy
from sb3_incrl.vec_env import TabularVecEnv

__all__ = [
    "PRQL",
    "DynaQ",
    "DynaQPlus",
    "EnvModel",
    "IncrementalAdapt",
    "PrioritizedSweepingQ",
    "TabularPolicy",
    "TabularQ",
    "TabularVecEnv",
]
__version__ = "0.2.0"

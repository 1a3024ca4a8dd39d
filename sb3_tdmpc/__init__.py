"""sb3_tdmpc: the TD-MPC family of model-based RL algorithms as Stable-Baselines3 algorithms."""

from sb3_tdmpc.tdmpc2 import TDMPC2
from sb3_tdmpc.version import __version__

__all__ = ["TDMPC2", "__version__"]

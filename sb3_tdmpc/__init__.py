"""sb3_tdmpc: the TD-MPC family of model-based RL algorithms as Stable-Baselines3 algorithms."""

from sb3_tdmpc.common.her import HerSequenceReplayBuffer
from sb3_tdmpc.envs import register_envs
from sb3_tdmpc.tdmpc import TDMPC
from sb3_tdmpc.tdmpc2 import TDMPC2
from sb3_tdmpc.version import __version__

# The paper's DMControl / Meta-World ids (dmc/walker-walk-v0, mw/reach-v3); registering imports neither library.
register_envs()

__all__ = ["TDMPC", "TDMPC2", "HerSequenceReplayBuffer", "__version__"]

from sb3_tdmpc.tdmpc2.policies import CnnPolicy, MlpPolicy, MultiInputPolicy, TDMPC2Policy
from sb3_tdmpc.tdmpc2.tdmpc2 import TDMPC2

__all__ = ["TDMPC2", "CnnPolicy", "MlpPolicy", "MultiInputPolicy", "TDMPC2Policy"]

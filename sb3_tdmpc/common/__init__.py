"""Machinery shared by TDMPC2 and TDMPC: sequence replay buffers, world-model layers, the planner, the base class."""

from sb3_tdmpc.common.buffers import DictSequenceReplayBuffer, SequenceReplayBuffer
from sb3_tdmpc.common.image_buffers import ImageSequenceReplayBuffer
from sb3_tdmpc.common.her import HerSequenceReplayBuffer
from sb3_tdmpc.common.prioritized import (
    DictPrioritizedSequenceReplayBuffer,
    PrioritizedImageSequenceReplayBuffer,
    PrioritizedSequenceReplayBuffer,
)

__all__ = [
    "DictPrioritizedSequenceReplayBuffer",
    "DictSequenceReplayBuffer",
    "HerSequenceReplayBuffer",
    "ImageSequenceReplayBuffer",
    "PrioritizedImageSequenceReplayBuffer",
    "PrioritizedSequenceReplayBuffer",
    "SequenceReplayBuffer",
]

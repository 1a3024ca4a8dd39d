"""What machine and libraries a benchmark ran on, for its results file: results from different CPUs differ in speed
and, through ``precision="auto"``, in what they compute (bfloat16 products only where the CPU has them natively)."""

import os
import platform
from pathlib import Path

import stable_baselines3
import torch as th
from stable_baselines3.common.utils import get_device

from sb3_tdmpc.common.precision import native_bfloat16, resolve_precision
from sb3_tdmpc.version import __version__


def cpu_name() -> str:
    """
    :return: the CPU's model name (``/proc/cpuinfo``; where that is missing, what :mod:`platform` knows)
    """
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_summary(device: th.device | str = "auto") -> dict[str, object]:
    """
    :param device: the device the benchmark's models run on ("auto": CUDA when available, as SB3 and the zoo pick)
    :return: the CPU's name, its number of cores, whether it multiplies bfloat16 natively, the device and what
        ``precision="auto"`` computes in there, the torch version and the platform
    """
    device = get_device(device)
    return {
        "cpu": cpu_name(),
        "cpus": os.cpu_count(),
        "native_bfloat16": native_bfloat16("cpu"),
        "device": th.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "auto_precision": resolve_precision("auto", device),
        "torch": th.__version__,
        "platform": platform.platform(),
    }


def library_versions() -> dict[str, str]:
    """:return: the versions of Python, of this package and of Stable-Baselines3 (torch's is in :func:`machine_summary`)"""
    return {
        "python": platform.python_version(),
        "sb3_tdmpc": __version__,
        "stable_baselines3": stable_baselines3.__version__,
    }

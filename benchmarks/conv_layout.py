"""
Speed of the pixel encoders' conv stacks on channel-first (NCHW) and channels-last (NHWC) images: a forward and
backward pass of each algorithm's ``CnnPolicy`` conv stack at its paper's observation (TD-MPC2: 3 stacked 64x64 RGB
frames, 9x64x64; TD-MPC: 9x84x84), by number of images (default 256 and 1024).

Both layouts run on the same encoder and the same images, alternately call by call (median of ``--repeats``), so
that both see the same machine. The encoders convolve channels-last (:func:`sb3_tdmpc.common.encoders.channels_last`);
the channel-first column is the same stack given the channel-first images.

    python benchmarks/conv_layout.py --threads 1     # -> benchmarks/results/conv_layout_cpu.json
    python benchmarks/conv_layout.py --images 64 --repeats 3
"""

import argparse
import datetime
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_tdmpc import __version__
from sb3_tdmpc.common.encoders import PixelEncoder, TDMPCPixelEncoder, channels_last
from sb3_tdmpc.common.hardware import machine_summary

# Each algorithm's conv stack and its paper's observation.
ENCODERS = {"TDMPC2": (PixelEncoder, (9, 64, 64)), "TDMPC": (TDMPCPixelEncoder, (9, 84, 84))}


def pass_ms(encoder: th.nn.Module, images: th.Tensor) -> float:
    """:return: milliseconds of one forward and backward pass of the conv stack on ``images`` (gradients cleared)"""
    encoder.zero_grad(set_to_none=True)
    start = time.perf_counter()
    encoder.convs(images).square().mean().backward()
    return (time.perf_counter() - start) * 1e3


def measure(algo: str, count: int, repeats: int) -> dict:
    """Median milliseconds of both layouts on ``count`` images of ``algo``'s observation, alternating."""
    encoder_class, shape = ENCODERS[algo]
    th.manual_seed(0)
    encoder = encoder_class(spaces.Box(0, 255, shape, np.uint8))
    first = th.rand(count, *shape)
    last = channels_last(first)
    samples: dict[str, list[float]] = {"channel_first": [], "channels_last": []}
    pass_ms(encoder, first), pass_ms(encoder, last)  # warm-up
    for _ in range(repeats):
        samples["channel_first"].append(pass_ms(encoder, first))
        samples["channels_last"].append(pass_ms(encoder, last))
    medians = {layout: statistics.median(times) for layout, times in samples.items()}
    return {
        "algo": algo,
        "shape": list(shape),
        "images": count,
        "channel_first_ms": medians["channel_first"],
        "channels_last_ms": medians["channels_last"],
        "speedup": medians["channel_first"] / medians["channels_last"],
        "samples_ms": samples,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algos", nargs="+", choices=list(ENCODERS), default=list(ENCODERS))
    parser.add_argument("--images", type=int, nargs="+", default=[256, 1024], help="images per pass")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's default)")
    parser.add_argument("--repeats", type=int, default=5, help="timed passes per layout (median)")
    parser.add_argument("--output", type=Path, default=Path("benchmarks/results/conv_layout_cpu.json"))
    args = parser.parse_args(argv)
    if args.threads is not None:
        th.set_num_threads(args.threads)
    load_before = [round(x, 2) for x in os.getloadavg()]
    results = [measure(algo, count, args.repeats) for algo in args.algos for count in args.images]
    print(f"torch {th.__version__}, {th.get_num_threads()} threads, load average before {load_before}")
    print(f"{'algo':7} {'images':>14} {'channel-first ms':>17} {'channels-last ms':>17} {'speed-up':>9}")
    for row in results:
        images = f"{row['images']}x{'x'.join(map(str, row['shape']))}"
        print(
            f"{row['algo']:7} {images:>14} {row['channel_first_ms']:>17.1f} {row['channels_last_ms']:>17.1f} "
            f"{row['speedup']:>8.2f}x"
        )
    report = {
        "machine": machine_summary("cpu"),
        "threads": th.get_num_threads(),
        "load_before": load_before,
        "load_after": [round(x, 2) for x in os.getloadavg()],
        "date": datetime.date.today().isoformat(),
        "versions": {"python": platform.python_version(), "sb3_tdmpc": __version__},
        "command": "python benchmarks/conv_layout.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "results": results,
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(report, indent=2))
    print(f"written to {args.output}")


if __name__ == "__main__":
    main()

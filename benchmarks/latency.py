"""
Acting latency of TDMPC2 at batch 1, on HalfCheetah-v5 shapes (observation 17, action 6): ``predict`` planning with
MPPI and with CEM (default planning settings: 512 samples, 6 iterations, horizon 3), ``predict`` with the policy prior
(``mpc=False``), and the exported TorchScript actor (``sb3_tdmpc.export.export_torchscript``, loaded back with
``torch.jit.load``; and the ONNX file run by onnxruntime when the ``export`` extra is installed).

Every call is ``deterministic=True`` (evaluation/deployment) on one observation, numpy in and numpy out, so the
conversions a caller pays are included. The ways of acting are measured in rounds, in a random order per round, so
that all see the same machine (a shared machine's speed moves within a minute); in each round a way of acting makes
one untimed call (the caches then hold its weights, as for a controller that acts the same way at every step), then
one timed call (planning) or several (the others). The table gives the median and the 10th/90th percentiles per
call; the load average before and after goes into the JSON (default ``benchmarks/results/latency_<device>.json``).
The weights are untrained: latency does not depend on them.

    python benchmarks/latency.py                     # sizes 1 and 5, 21 planning calls each
    python benchmarks/latency.py --sizes 5 --rounds 11 --threads 1
"""

import argparse
import dataclasses
import json
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from speed import OBS_DIM, make_env, synchronize

from sb3_tdmpc import TDMPC2
from sb3_tdmpc.common.hardware import cpu_name
from sb3_tdmpc.export import export_onnx, export_torchscript

LABELS = {
    "mppi": "predict, MPPI",
    "cem": "predict, CEM",
    "prior": "predict, mpc=False",
    "torchscript": "TorchScript actor",
    "onnx": "ONNX (onnxruntime)",
}


def acting_calls(model: TDMPC2, device: th.device, folder: Path) -> dict[str, Callable[[], np.ndarray]]:
    """One batch-1 acting call per way of acting, each returning the env action."""
    obs = np.random.default_rng(0).normal(size=(1, OBS_DIM)).astype(np.float32)
    state: dict[str, Any] = {"mppi": None, "cem": None}
    mppi_config = model.planner_config()
    cem_config = dataclasses.replace(mppi_config, planner="cem")

    def plan_with(name: str, config) -> Callable[[], np.ndarray]:
        def call() -> np.ndarray:
            model.policy.planner_config = config
            action, state[name] = model.predict(obs, state=state[name], deterministic=True)
            return action

        return call

    def prior() -> np.ndarray:
        model.mpc = False
        try:
            return model.predict(obs, deterministic=True)[0]
        finally:
            model.mpc = True

    export_torchscript(model, folder / "actor.pt")
    torchscript_actor = th.jit.load(str(folder / "actor.pt"), map_location=device)

    def torchscript() -> np.ndarray:
        with th.inference_mode():
            action = torchscript_actor(th.as_tensor(obs, device=device))
        synchronize(device)
        return action.cpu().numpy()

    calls = {"mppi": plan_with("mppi", mppi_config), "cem": plan_with("cem", cem_config), "prior": prior}
    calls["torchscript"] = torchscript
    try:
        import onnxruntime
        import onnxscript  # noqa: F401  (the exporter needs it)
    except ImportError:
        print("onnxruntime/onnxscript not installed: no ONNX row (pip install -e '.[export]')")
        return calls
    export_onnx(model, folder / "actor.onnx")
    session = onnxruntime.InferenceSession(str(folder / "actor.onnx"), providers=["CPUExecutionProvider"])
    calls["onnx"] = lambda: session.run(None, {"observation": obs})[0]
    return calls


def benchmark_size(size: int, device: th.device, rounds: int, fast_calls: int) -> dict[str, Any]:
    env, env_name = make_env()
    model = TDMPC2("MlpPolicy", env, policy_kwargs=dict(model_size=size), buffer_size=10_000, device=device, seed=0)
    with tempfile.TemporaryDirectory() as folder:
        calls = acting_calls(model, device, Path(folder))
        reference = calls["prior"]()
        for name in ("torchscript", "onnx"):
            if name in calls:  # the exported modules act as predict with mpc=False
                np.testing.assert_allclose(calls[name](), reference, rtol=0, atol=1e-4)
        for call in calls.values():  # warm-up
            for _ in range(2):
                call()
        samples: dict[str, list[float]] = {name: [] for name in calls}
        order = np.random.default_rng(0)
        for _ in range(rounds):
            for name in order.permutation(list(calls)):
                # Untimed first: the first call after another way of acting finds its weights out of the caches,
                # which a controller acting one way at every step does not see.
                calls[name]()
                for _ in range(1 if name in ("mppi", "cem") else fast_calls):
                    start = time.perf_counter()
                    calls[name]()
                    samples[name].append(1000 * (time.perf_counter() - start))
    results: dict[str, Any] = {
        "env": env_name,
        "model_size": size,
        "parameters": sum(p.numel() for p in model.policy.parameters()),
        "actor_parameters": sum(p.numel() for p in model.policy.make_actor().parameters()),
    }
    for name, times in samples.items():
        deciles = statistics.quantiles(times, n=10)
        results[name] = {
            "median_ms": statistics.median(times),
            "p10_ms": deciles[0],
            "p90_ms": deciles[-1],
            "calls": len(times),
            "samples_ms": times,
        }
    return results


def print_table(report: dict[str, Any]) -> None:
    print(
        f"\ndevice {report['device']}, {report['threads']} threads, torch {report['torch']}; load average "
        f"{report['load_before']} -> {report['load_after']} (1, 5, 15 min)"
    )
    header = f"{'size':>4} {'parameters':>10} {'way of acting':<20} {'median ms':>10} {'p10 ms':>8} {'p90 ms':>8} {'calls':>6}"
    print(header)
    print("-" * len(header))
    for size, result in report["sizes"].items():
        for name, label in LABELS.items():
            if name not in result:
                continue
            row = result[name]
            parameters = result["parameters"] if name in ("mppi", "cem", "prior") else result["actor_parameters"]
            print(
                f"{size:>4} {parameters:>10,} {label:<20} {row['median_ms']:>10.3f} {row['p10_ms']:>8.3f} "
                f"{row['p90_ms']:>8.3f} {row['calls']:>6}"
            )
    print("batch 1, deterministic=True, numpy in and out; parameters: the whole policy, or the exported actor's")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 5])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--rounds", type=int, default=21, help="rounds: one timed call of each planner per round")
    parser.add_argument("--fast-calls", type=int, default=20, help="timed calls per round of the prior and the exports")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's default)")
    parser.add_argument("--output", default="benchmarks/results/latency_{device}.json", help="JSON path")
    args = parser.parse_args()
    if args.threads is not None:
        th.set_num_threads(args.threads)
    device = th.device(args.device)
    load_before = [round(x, 2) for x in os.getloadavg()]
    sizes = {size: benchmark_size(size, device, args.rounds, args.fast_calls) for size in args.sizes}
    report = {
        "device": th.cuda.get_device_name(device) if device.type == "cuda" else f"cpu ({cpu_name()})",
        "threads": th.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "torch": th.__version__,
        "load_before": load_before,
        "load_after": [round(x, 2) for x in os.getloadavg()],
        "command": "python benchmarks/latency.py " + " ".join(sys.argv[1:]),
        "sizes": sizes,
    }
    print_table(report)
    path = Path(args.output.format(device=device.type))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2))
    print(f"written to {path}")


if __name__ == "__main__":
    main()

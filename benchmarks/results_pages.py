"""
The tables and plots of the manual's results pages, made from the benchmarks' results files
(``benchmarks/results/*.json``): for each file, ``docs/results/tables/<file>.rst`` holds its tables headed by the
machine, date, library versions and commands the file records ("not recorded" where it holds none), and
``docs/results/plots/<file>.png`` its curves where it has some. The pages ``docs/results/*.rst`` include them. The
replication results (``replication_<algo>.json``, written by ``benchmarks/replication.py``) go into
``tables/replication.rst``, which says so when there are none.

    python benchmarks/results_pages.py            # write the tables and the plots
    python benchmarks/results_pages.py --check    # exit 1 if a table is missing or differs from its results file
"""

import argparse
import json
import math
import re
import shlex
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS_DIR = ROOT / "benchmarks" / "results"
PAGES_DIR = ROOT / "docs" / "results"
NOT_RECORDED = "not recorded"
# Results files without a table: benchmarks/speed_ab.py compares two source trees of the package (a tool for changes
# to its code), not the package as released.
WITHOUT_TABLE = ("speed_ab_",)
REPLICATION_PREFIX = "replication_"
# The flags of benchmarks/learning.py, in the order its commands are written, for files that record its arguments.
LEARNING_FLAGS = {
    "env": "--env",
    "algos": "--algos",
    "precisions": "--precisions",
    "first_seed": "--first-seed",
    "seeds": "--seeds",
    "steps": "--steps",
    "eval_freq": "--eval-freq",
    "eval_episodes": "--eval-episodes",
    "jobs": "--jobs",
    "log_folder": "-f",
}
SPEED_CALLS = {
    "predict_1": "predict, 1 env",
    "predict_8": "predict, 8 envs",
    "update": "update",
    "learn_step": "learn, per env step",
}
LATENCY_WAYS = {
    "mppi": "MPPI plan (predict)",
    "cem": "CEM plan (predict)",
    "prior": "prior (mpc=False)",
    "torchscript": "TorchScript actor",
    "onnx": "ONNX actor (onnxruntime)",
}

Json = dict[str, Any]


def number(value: float | None) -> str:
    """A measured value with its meaningful digits: whole numbers from 100 on, three significant digits below."""
    if value is None or math.isnan(value):
        return "n/a"
    return f"{value:.0f}" if abs(value) >= 100 else f"{value:.3g}"


def spread(values: list[float]) -> str:
    """Mean ± standard deviation over seeds, then each seed's value (one value alone for one seed)."""
    finite = [value for value in values if not math.isnan(value)]
    if len(values) == 1 or not finite:
        return number(values[0])
    seeds = ", ".join(number(value) for value in values)
    return f"{number(float(np.mean(finite)))} ± {number(float(np.std(finite)))} ({seeds})"


def minutes_text(minutes: float | None) -> str:
    """Minutes to a tenth (NaN: no training episode finished), or "not recorded"."""
    return NOT_RECORDED if minutes is None else "n/a" if math.isnan(minutes) else f"{minutes:.1f}"


def list_table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = [".. list-table::", "   :header-rows: 1", ""]
    for row in [header, *rows]:
        lines.append(f"   * - {row[0]}")
        lines += [f"     - {cell}" for cell in row[1:]]
    return [*lines, ""]


def learning_command(arguments: Json) -> str:
    """The ``benchmarks/learning.py`` command line of the arguments a results file records."""
    tokens = ["python", "benchmarks/learning.py"]
    for key, flag in LEARNING_FLAGS.items():
        value = arguments.get(key)
        if value is None or value == []:
            continue
        tokens += [flag, *map(str, value)] if isinstance(value, list) else [flag, str(value)]
    for algo, extra in arguments.get("algo_args") or []:
        tokens += ["--algo-args", algo, extra]
    if arguments.get("plot_only"):
        tokens.append("--plot-only")
    for path in arguments.get("merge") or []:
        tokens += ["--merge", path]
    if arguments.get("output"):
        tokens += ["--output", arguments["output"]]
    return shlex.join(tokens)


def commands(record: Json) -> list[str]:
    """The commands a record holds: those that trained the models it evaluates, its own, the one that reported it."""
    command = record.get("command_line") or record.get("command")
    own = [learning_command(command)] if isinstance(command, dict) else [command] if command else []
    earlier = record.get("earlier_commands", [])  # the runs that a file's last command continued
    return [*record.get("training_commands", []), *earlier, *own, *filter(None, [record.get("report_command")])]


def machine_text(record: Json) -> str:
    """CPU, cores and GPU of the machine a record was measured on, and what else the record says about it."""
    machine, device = record.get("machine"), record.get("device")
    cpu = cores = gpu = None
    notes = []
    if isinstance(machine, dict):
        cpu, cores = machine.get("cpu"), machine.get("cpus")
        if "device" in machine:  # the device SB3 picks by default: a CUDA GPU where there is one
            gpu = "none" if machine["device"] == "cpu" else machine["device"]
        if "auto_precision" in machine:
            notes.append(f'precision "auto" computes in {machine["auto_precision"]} there')
    elif isinstance(machine, str):
        notes.append(f"recorded as {machine!r}")
    if isinstance(device, str):  # the device measured: "cpu (<model name>)" or a CUDA device's name
        if device.startswith("cpu (") and device.endswith(")"):
            cpu = device[len("cpu (") : -1]
        else:
            gpu = device
    cores = record.get("cpu_count", cores)
    threads = record.get("threads") or (record.get("settings") or {}).get("threads")
    if threads:
        notes.append(f"{threads} torch thread{'s' if threads > 1 else ''}")
    if "load_before" in record:
        notes.append(f"load average {record['load_before']} before, {record['load_after']} after")
    if record.get("steal_percent") is not None:
        notes.append(f"hypervisor steal {record['steal_percent']} %")
    text = f"CPU {cpu or NOT_RECORDED}, {f'{cores} cores' if cores else f'cores {NOT_RECORDED}'}, GPU {gpu or NOT_RECORDED}"
    return "; ".join([text, *notes])


def versions_text(record: Json) -> str:
    machine = record.get("machine")
    found: dict[str, str] = {}
    if isinstance(machine, dict) and "torch" in machine:
        found["torch"] = machine["torch"]
    elif isinstance(machine, str) and "torch " in machine:
        found["torch"] = machine.split("torch ", 1)[1]
    if "torch" in record:
        found["torch"] = record["torch"]
    found |= record.get("versions", {})
    text = ", ".join(f"{name} {version}" for name, version in found.items())
    if "versions" in record:
        return text
    return f"{text}; other libraries {NOT_RECORDED}" if text else NOT_RECORDED


def provenance(record: Json) -> list[str]:
    """The field list that heads a table: machine, date, versions and commands of the record."""
    lines = [
        f":Machine: {machine_text(record)}",
        f":Date: {record.get('date') or NOT_RECORDED}",
        f":Versions: {versions_text(record)}",
    ]
    listed = commands(record)
    if not listed:
        return [*lines, f":Command: {NOT_RECORDED}", ""]
    return [*lines, ":Command:", "", "   .. code-block:: text", "", *(f"      {command}" for command in listed), ""]


def image(name: str, alt: str) -> list[str]:
    return [f".. image:: /results/plots/{name}.png", f"   :alt: {alt}", ""]


def seeds_text(seeds: list[int]) -> str:
    return f"seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, seeds))}"


def learning_records(result: Json) -> list[tuple[Json, dict[str, list[int]]]]:
    """Each invocation whose runs the file holds (oldest first), with the seeds of its runs per label."""
    records = []
    for record in [*result.get("merged_parts", []), result]:
        first = record["command"].get("first_seed", 0)
        records.append((record, {label: list(range(first, first + len(paths))) for label, paths in record["runs"].items()}))
    return records


def learning_page(name: str, result: Json) -> list[str]:
    """benchmarks/learning.py: the eval return of every seed at every evaluation, per label (algorithm, precision)."""
    records = learning_records(result)
    order = [label for _, seeds in records for label in seeds]
    labels = sorted(result["curves"], key=lambda label: order.index(label) if label in order else len(order))
    lines = []
    minutes: dict[str, dict[int, float]] = {label: {} for label in labels}
    for record, seeds in records:
        if len(records) > 1:
            runs = "; ".join(f"{label} ({seeds_text(label_seeds)})" for label, label_seeds in seeds.items())
            lines += [f"Runs of {runs}:", ""]
        lines += provenance(record)
        for label, label_seeds in seeds.items():
            times = record.get("training_time_s_per_run", {}).get(label, [])
            minutes.setdefault(label, {}).update({seed: time / 60 for seed, time in zip(label_seeds, times, strict=False)})
    episodes = result["command"]["eval_episodes"]
    lines += [
        f"Mean return of {episodes} deterministic evaluation episodes, {result['command']['env']}: mean ± standard "
        "deviation over seeds, then each seed's.",
        "",
    ]
    first = result["command"].get("first_seed", 0)
    # files of single invocations may not list the seeds: those of the command's runs
    curves = {
        label: curve | {"seeds": curve.get("seeds") or list(range(first, first + len(curve["per_seed"])))}
        for label, curve in result["curves"].items()
    }
    steps = curves[labels[0]]["steps"]
    header = ["env step", *(f"{label}, {seeds_text(curves[label]['seeds'])}" for label in labels)]
    rows = [
        [f"{step:,}", *(spread([seed[index] for seed in curves[label]["per_seed"]]) for label in labels)]
        for index, step in enumerate(steps)
    ]
    time_cells = [", ".join(minutes_text(minutes[label].get(seed)) for seed in curves[label]["seeds"]) for label in labels]
    rows.append(["training time per run (min)", *time_cells])
    return [*lines, *list_table(header, rows), *image(name, f"learning curves of {', '.join(labels)}")]


def plot_learning(result: Json, path: Path) -> None:
    curves = {label: (curve["steps"], np.asarray(curve["per_seed"], dtype=float)) for label, curve in result["curves"].items()}
    draw(curves, f"{result['command']['env']} (deterministic evaluations)", "mean eval return", path)


def draw(curves: dict[str, tuple[list[int], np.ndarray]], title: str, ylabel: str, path: Path) -> None:
    """Each label's mean over seeds with a marker per evaluation, and each seed's curve thin in the same color."""
    draw_panels({title: curves}, ylabel, "env steps", path)


def draw_panels(panels: dict[str, dict[str, tuple[list[int], np.ndarray]]], ylabel: str, xlabel: str, path: Path) -> None:
    """One panel per title, side by side, drawn as :func:`draw` draws its curves."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, all_axes = plt.subplots(1, len(panels), figsize=(6.4 * len(panels), 3.6), squeeze=False)
    for axes, (title, curves) in zip(all_axes[0], panels.items(), strict=True):
        for index, (label, (steps, per_seed)) in enumerate(curves.items()):
            color = f"C{index}"
            reached = ~np.isnan(per_seed).all(axis=0)  # the mean over the seeds that reached each point
            mean = np.nanmean(per_seed[:, reached], axis=0)
            axes.plot(np.asarray(steps)[reached], mean, marker="o", color=color, label=f"{label} ({len(per_seed)} seeds)")
            for seed in per_seed if len(per_seed) > 1 else []:
                axes.plot(steps, seed, color=color, alpha=0.3, linewidth=0.8)
        axes.set(title=title, xlabel=xlabel, ylabel=ylabel)
        axes.grid(alpha=0.3)
        axes.legend(fontsize=8)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=100, metadata={"Software": None})
    plt.close(figure)


def speed_page(name: str, result: Json) -> list[str]:
    """benchmarks/speed.py: the median time of each call, per model size and precision."""
    lines = provenance(result)
    for size, measured in result["sizes"].items():
        if "precisions" in measured:
            precisions = measured["precisions"]
        else:  # files that hold one setting's calls directly
            precisions = {"compile=True (precision not recorded)": {call: measured[call] for call in SPEED_CALLS}}
        header = ["call", *(f"{precision} ms" for precision in precisions)]
        header += [f"{precision} vs fp32 floor" for precision in precisions]
        if "float32" in precisions and len(precisions) > 1:
            header += [f"{precision} / float32" for precision in precisions if precision != "float32"]
        rows = []
        for call, label in SPEED_CALLS.items():
            row = [label]
            for calls in precisions.values():
                rate = f" ({calls[call]['steps_per_s']:.1f} steps/s)" if "steps_per_s" in calls[call] else ""
                row.append(f"{calls[call]['median_ms']:.1f}{rate}")
            row += [f"{calls[call]['ratio_vs_official']:.2f}" for calls in precisions.values()]
            if "float32" in precisions and len(precisions) > 1:
                base = precisions["float32"][call]["median_ms"]
                row += [
                    f"{calls[call]['median_ms'] / base:.2f}"
                    for precision, calls in precisions.items()
                    if precision != "float32"
                ]
            rows.append(row)
        throughputs = [calls[call]["throughput_gflops"] for calls in precisions.values() for call in SPEED_CALLS]
        bf16 = [
            calls[call]["bf16_throughput_gflops"]
            for calls in precisions.values()
            for call in SPEED_CALLS
            if "bf16_throughput_gflops" in calls[call]
        ]
        gemm = f"fp32 GEMM throughput beside the timed calls {min(throughputs):.0f}-{max(throughputs):.0f} GFLOP/s"
        if bf16:
            gemm += f", bf16 {min(bf16):.0f}-{max(bf16):.0f} GFLOP/s"
        lines += [
            f"Model size {size} ({measured['parameters']:,} parameters, {measured['env']} shapes); {gemm}.",
            "",
            *list_table(header, rows),
        ]
    return lines


def latency_page(name: str, result: Json) -> list[str]:
    """benchmarks/latency.py: batch-1 latency of each way to act, median and 90th percentile."""
    header = ["model", *LATENCY_WAYS.values()]
    rows = []
    for size, measured in result["sizes"].items():
        model = f"size {size} ({measured['parameters'] / 1e6:.1f}M; actor {measured['actor_parameters'] / 1e6:.2f}M)"
        cells = [f"{number(measured[way]['median_ms'])} (p90 {number(measured[way]['p90_ms'])})" for way in LATENCY_WAYS]
        rows.append([model, *cells])
    intro = f"Milliseconds per call, median (90th percentile), {next(iter(result['sizes'].values()))['env']} shapes."
    return [*provenance(result), intro, "", *list_table(header, rows)]


def gemm_page(name: str, result: Json) -> list[str]:
    """benchmarks/gemm_shapes.py: microseconds of each product by rows, whole and in two halves of the rows."""
    lines = provenance(result)
    for dtype in dict.fromkeys(row["dtype"] for row in result["results"]):
        measured = [row for row in result["results"] if row["dtype"] == dtype]
        shapes = list(dict.fromkeys(row["shape"] for row in measured))
        by_cell = {(row["rows"], row["shape"]): row for row in measured}
        rows = []
        for count in sorted({row["rows"] for row in measured}):
            cells = [by_cell.get((count, shape)) for shape in shapes]
            rows.append([str(count), *(f"{row['linear_us']:.0f} / {row['halves_us']:.0f}" if row else "n/a" for row in cells)])
        lines += [
            f"{dtype}: microseconds of the whole product / of two products of half the rows each, by rows.",
            "",
            *list_table(["rows", *(f"{shape} ({dtype})" for shape in shapes)], rows),
        ]
    return lines


def conv_layout_page(name: str, result: Json) -> list[str]:
    """benchmarks/conv_layout.py: a forward and backward pass of each conv stack on channel-first and channels-last."""
    rows = [
        [
            row["algo"],
            f"{row['images']} x {'x'.join(map(str, row['shape']))}",
            number(row["channel_first_ms"]),
            number(row["channels_last_ms"]),
            f"{row['speedup']:.2f}x",
        ]
        for row in result["results"]
    ]
    header = ["conv stack", "images", "channel-first ms", "channels-last ms", "speed-up"]
    intro = "Milliseconds of a forward and backward pass (median), both layouts alternately on the same images."
    return [*provenance(result), intro, "", *list_table(header, rows)]


def planner_vs_prior_page(name: str, result: Json) -> list[str]:
    """benchmarks/planner_vs_prior.py: each checkpoint's return planning and with the policy prior alone."""
    runs = result["runs"]
    steps = sorted({row["step"] for rows in runs.values() for row in rows})
    header = ["step", *(f"{run}, {way}" for run in runs for way in ("planning", "prior alone"))]
    if len(runs) > 1:
        header += [f"mean over the {len(runs)} runs, {way}" for way in ("planning", "prior alone")]
    table = []
    for step in steps:
        rows = [next((row for row in runs[run] if row["step"] == step), None) for run in runs]
        cells = [
            f"{number(row[f'{way}_mean'])} ± {number(row[f'{way}_std'])}" if row else "n/a"
            for row in rows
            for way in ("planner", "prior")
        ]
        if len(runs) > 1:
            for way in ("planner", "prior"):
                means = [row[f"{way}_mean"] for row in rows if row]
                cells.append(f"{number(float(np.mean(means)))} ± {number(float(np.std(means)))}")
        table.append([f"{step:,}", *cells])
    intro = (
        f"Mean ± standard deviation of the return over {result['episodes']} deterministic episodes (eval seed "
        f"{result['seed']}, the same starts for every model and way of acting); across runs, the mean and spread of the "
        "run means."
    )
    return [*provenance(result), intro, "", *list_table(header, table)]


def multitask_page(name: str, result: Json) -> list[str]:
    """benchmarks/multitask.py: one multitask model against single-task runs, per task."""
    kinds = [(task, kind) for task, by_kind in result["runs"].items() for kind, curves in by_kind.items() if curves]
    steps = sorted({int(step) for task, kind in kinds for curve in result["runs"][task][kind] for step in curve})
    rows = [
        [f"{step:,}", *(spread([curve[str(step)] for curve in result["runs"][task][kind]]) for task, kind in kinds)]
        for step in steps
    ]
    minutes = {
        kind: ", ".join(minutes_text(seconds / 60) for seconds in times) for kind, times in result["train_seconds"].items()
    }
    rows.append(["training time per run (min)", *(minutes[kind] for _, kind in kinds)])
    settings = result["settings"]
    intro = (
        f"Mean return of {settings['eval_episodes']} deterministic episodes per task and evaluation, by steps of the "
        f"task; model size {settings['model_size']}, precision {settings['precision']!r}, {settings['seeds']} seed(s)."
    )
    return [
        *provenance(result),
        intro,
        "",
        *list_table(["steps of the task", *(f"{task}, {kind}" for task, kind in kinds)], rows),
    ]


def adaptation_page(name: str, result: Json) -> list[str]:
    """benchmarks/adaptation.py: a trained multitask model adapted to a new task, against training from scratch."""
    settings, runs = result["settings"], result["runs"]
    steps = sorted({int(step) for curves in runs.values() for curve in curves for step in curve})
    rows = [[f"{step:,}", *(spread([curve[str(step)] for curve in runs[mode]]) for mode in runs)] for step in steps]
    rows.append(
        [
            "training time per run (min)",
            *(", ".join(minutes_text(s / 60) for s in result["train_seconds"][mode]) for mode in runs),
        ]
    )
    intro = (
        f"{settings['env']} after training on {', '.join(settings['trained_tasks'])} (model {settings['model']}); mean "
        f"return of {settings['eval_episodes']} deterministic episodes every {settings['eval_freq']} steps, "
        f"{settings['seeds']} seeds, a seed phase of {settings['learning_starts']} random steps for every run."
    )
    return [*provenance(result), intro, "", *list_table(["steps", *runs], rows), *image(name, "adaptation curves")]


def plot_adaptation(result: Json, path: Path) -> None:
    curves = {}
    for mode, runs in result["runs"].items():
        steps = sorted(int(step) for step in runs[0])
        curves[mode] = (steps, np.array([[run[str(step)] for step in steps] for run in runs], dtype=float))
    draw(curves, f"{result['settings']['env']}: adapted or trained from scratch", "mean eval return", path)


def compare_page(name: str, result: Json) -> list[str]:
    """Reports of ``python -m sb3_tdmpc.compare`` runs: the evaluations per algorithm (and per task of a task group)."""
    lines = []
    for part in result["parts"]:
        lines += [f"Runs of {', '.join(part['labels'])}:", "", *provenance(part)]
    metric, episodes = result["metric"], result["eval_episodes"]
    if "tasks" in result:  # a task group: one column per task
        tasks = list(result["tasks"])
        (label, curve), *_ = result["curves"].items()
        per_task = result["tasks_in_env"]
        header = ["env steps (per task)", *tasks, "all tasks"]
        rows = []
        for index, step in enumerate(curve["steps"]):
            cells = [spread([seed[index] for seed in result["tasks"][task][label]["per_seed"]]) for task in tasks]
            rows.append([f"{step:,} ({step // per_task:,})", *cells, spread([seed[index] for seed in curve["per_seed"]])])
        for reference, values in result.get("reference", {}).items():
            rows.append([reference, *(number(values[task]) for task in tasks), "n/a"])
        intro = f"{label}: mean {metric} of the {episodes} deterministic episodes of each evaluation, per task."
        return [*lines, intro, "", *list_table(header, rows), *image(name, f"{result['env']} per task")]
    steps = next(iter(result["curves"].values()))["steps"]
    value = (lambda rate: f"{rate:.2f}") if metric == "success rate" else number
    rows = []
    for label, curve in result["curves"].items():
        cells = [
            value(mean) if low == high else f"{value(mean)} [{value(low)}, {value(high)}]"
            for mean, low, high in zip(curve["mean"], curve["min"], curve["max"], strict=True)
        ]
        rows.append([label, str(curve["seeds"]), *cells])
    intro = f"{result['env']}: {metric} of {episodes} deterministic episodes, mean over seeds [min, max], by env step."
    return [
        *lines,
        intro,
        "",
        *list_table(["algorithm", "seeds", *(f"{step:,}" for step in steps)], rows),
        *image(name, result["env"]),
    ]


def plot_compare(result: Json, path: Path) -> None:
    if "tasks" in result:
        curves = {
            task: (by_label[label]["steps"], np.asarray(by_label[label]["per_seed"], dtype=float))
            for task, by_label in result["tasks"].items()
            for label in by_label
        }
    else:
        curves = {
            label: (curve["steps"], np.asarray([curve["mean"]], dtype=float)) for label, curve in result["curves"].items()
        }
    draw(curves, result["env"], f"mean eval {result['metric']}", path)


def pixels_page(name: str, result: Json) -> list[str]:
    """benchmarks/pixels.py: each algorithm's evaluations on a pixel id by step, random actions, the published point,
    and each run's throughput by phase."""
    lines = [*provenance(result)]
    if result.get("conditions"):
        lines += [f"Conditions: {result['conditions']}.", ""]
    runs = result["runs"]
    steps = sorted({step for report in runs.values() for step in report["eval_steps"]})
    repeats = {report["action_repeat"] for report in runs.values()}
    repeat = repeats.pop() if len(repeats) == 1 else None  # env steps beside agent steps when all runs share it
    rows = []
    for algo, report in runs.items():
        values = dict(zip(report["eval_steps"], report["eval_returns"], strict=True))
        cells = [number(values.get(step, math.nan)) for step in steps]
        rows.append([algo, str(report["action_repeat"]), f"{report['agent_steps']:,}", *cells])
    episodes = next(iter(runs.values()))["eval_episodes"]
    columns = [f"{step:,}" if repeat is None else f"{step:,} ({repeat * step:,})" for step in steps]
    unit = "agent step" if repeat is None else "agent step (env step)"
    lines += [
        f"{result['env']}: mean return of {episodes} deterministic evaluation episodes, by {unit}.",
        "",
        *list_table(["algorithm", "action repeat", "agent steps trained", *columns], rows),
    ]
    random = result["random_actions"]
    if random["episodes"]:
        lines += [
            f"Random actions (the runs' seed-phase episodes): mean return {number(random['mean'])} over "
            f"{random['episodes']} episodes, highest {number(random['max'])}.",
            "",
        ]
    blocks = sorted({(row["from"], row["to"]) for report in runs.values() for row in report.get("training_returns", [])})
    if blocks:
        cells: dict[str, dict[tuple[int, int], str]] = {algo: {} for algo in runs}
        for algo, report in runs.items():
            for row in report.get("training_returns", []):
                cells[algo][(row["from"], row["to"])] = f"{number(row['mean'])} ({row['episodes']})"
        lines += [
            "Training episodes after the seed phase (acting with training's exploration): mean return by block of agent"
            " steps, the episodes ending in it in brackets.",
            "",
            *list_table(
                ["algorithm", *(f"{start + 1:,}-{end:,}" for start, end in blocks)],
                [[algo, *(cells[algo].get(key, "n/a") for key in blocks)] for algo in runs],
            ),
        ]
    paper = result.get("published")
    if paper:
        lines += [
            f"Published {paper['algo']} pixel curve (``{paper['file']}``), first evaluation: {paper['mean']} "
            f"[{paper['min']}, {paper['max']}] over {paper['seeds']} seeds at {paper['agent_steps']:,} agent steps.",
            "",
        ]
    speed_rows = []
    for algo, report in runs.items():
        speed = report["throughput"]
        speed_rows.append(
            [
                algo,
                f"{number(speed['seed_phase_env_steps_per_s'])} ({speed['seed_phase_episodes']})",
                f"{number(speed['training_env_steps_per_s'])} ({speed['training_episodes']})",
                ", ".join(number(value) for value in speed["training_env_steps_per_s_by_run"]),
                f"{number(speed['eval_seconds_per_episode'])} ({speed['evaluations_timed']})",
            ]
        )
    columns = ["algorithm", "seed phase, env steps/s", "training, env steps/s", "training by run, env steps/s"]
    lines += [
        "Throughput, from the runs' ``Monitor`` files (in brackets: the episodes, or evaluations, measured; by run: each"
        " run of the chain, oldest first):",
        "",
        *list_table([*columns, "seconds per evaluation episode"], speed_rows),
    ]
    return [*lines, *image(name, f"{result['env']} evaluations")]


def plot_pixels(result: Json, path: Path) -> None:
    curves = {
        algo: (report["eval_steps"], np.asarray([report["eval_returns"]], dtype=float))
        for algo, report in result["runs"].items()
    }
    draw_panels({result["env"]: curves}, "mean eval return", "agent steps", path)


def replication_page(results: dict[str, Json]) -> list[str]:
    """benchmarks/replication.py: per task our mean beside the authors' seeds at the published points, then the IQM."""
    if not results:
        return [
            "No replication results are stored: ``benchmarks/replication.py`` writes "
            "``benchmarks/results/replication_<algo>.json``, and this page shows it.",
            "",
        ]
    lines = []
    for name, result in results.items():
        algos = [result["algo"], *result["baselines"]]
        lines += [f".. rubric:: {result['algo']} against its published curves (``{name}.json``)", "", *provenance(result)]
        lines += run_origins_text(result)
        lines += [
            f"Budget: {result['budget_steps']:,} steps. Eval return: mean [min, max] (n = seeds) over our runs and "
            "over the authors' seeds.",
            "",
        ]
        for task, report in result["tasks"].items():
            authors = np.asarray(report["authors_at_published_steps"], dtype=float)
            rows = []
            for index, step in enumerate(report["steps"]):
                cells = [
                    range_cell(np.asarray(report["ours"][algo]["at_published_steps"], dtype=float)[:, index]) for algo in algos
                ]
                within = report["mean_within_authors_seeds"][result["algo"]][index]
                cells += [range_cell(authors[:, index]), {True: "yes", False: "no", None: "not reached"}[within]]
                rows.append([f"{step:,}", *cells])
            if not rows:
                lines += [f"{task}: no published evaluation point within the budget.", ""]
                continue
            unit = report.get("step_unit", "steps")
            header = [f"{task}, {unit}", *algos, "paper", "our mean within the authors' seeds"]
            lines += list_table(header, rows)
        if result["aggregate"]:
            sources = list(next(iter(result["aggregate"].values())))
            rows = [
                [f"{int(step):,}", *(iqm_cell(value) for value in values.values())]
                for step, values in result["aggregate"].items()
            ]
            lines += ["Interquartile mean of score / 1000 over tasks and seeds [95% stratified bootstrap interval]:", ""]
            lines += list_table(["step", *sources], rows)
        lines += image(name, f"{result['algo']} and its baselines beside the published curves, per task")
    return lines


def run_origins_text(result: Json) -> list[str]:
    """
    The runs of a replication report read from an earlier report (``--merge``), grouped by the report they came from:
    its date, machine and command; nothing where every run was read from the log folder of this report.
    """
    groups: dict[str, tuple[Json, list[str]]] = {}
    for task, report in result["tasks"].items():
        for algo, origins in report.get("origins", {}).items():
            seeds = report.get("seeds", {}).get(algo, [None] * len(origins))
            for origin, seed, run in zip(origins, seeds, report["runs"][algo], strict=True):
                if origin.get("command") == result.get("command") and origin.get("date") == result.get("date"):
                    continue
                report_origin = {key: value for key, value in origin.items() if key != "train_command"}
                key = json.dumps(report_origin, sort_keys=True)
                label = f"{algo} {task} " + (f"seed {seed}" if seed is not None else f"``{run}``")
                if origin.get("train_command"):
                    label += f" (trained with ``{origin['train_command']}``)"
                groups.setdefault(key, (report_origin, []))[1].append(label)
    lines = []
    for origin, labels in groups.values():
        lines += [
            f"Read from an earlier report (the evaluations it stored): {', '.join(labels)}; that report was made on "
            f"{origin.get('date') or NOT_RECORDED}, machine: {machine_text(origin)}, command ``{origin.get('command')}``.",
            "",
        ]
    return lines


def plot_replication(result: Json, path: Path) -> None:
    """Per task, our runs of each algorithm and the authors' seeds, up to the budget."""
    panels = {}
    for task, report in result["tasks"].items():
        curves: dict[str, tuple[list[int], np.ndarray]] = {}
        for algo, ours in report["ours"].items():
            curves[algo] = (ours["steps"], np.asarray(ours["per_seed"], dtype=float))
        for algo, paper in report["paper"].items():
            steps = np.asarray(paper["steps"])
            kept = steps <= result["budget_steps"]
            per_seed = np.asarray(paper["per_seed"], dtype=float).T  # stored (steps, seeds)
            curves[f"{algo} (paper)"] = (steps[kept].tolist(), per_seed[:, kept])
        panels[task] = curves
    unit = next(iter(result["tasks"].values())).get("step_unit", "agent")
    draw_panels(panels, "mean eval return", f"{unit} steps", path)


def iqm_cell(value: Json | None) -> str:
    """:return: an aggregate's IQM [interval] at one step, "not reached" where a task has no run that reached it"""
    return "not reached" if value is None else f"{value['iqm']:.3f} [{value['ci'][0]:.3f}, {value['ci'][1]:.3f}]"


def range_cell(values: np.ndarray) -> str:
    finite = values[~np.isnan(values)]
    if not finite.size:
        return "not reached"
    return f"{number(float(finite.mean()))} [{number(float(finite.min()))}, {number(float(finite.max()))}] (n={finite.size})"


def continued_text(kill: Json) -> str:
    """The step a killed run was continued at, and from which save: a checkpoint, the final save or the start."""
    saved = kill["continued_from"]
    source = "start" if saved is None else "checkpoint" if Path(saved).name.startswith("rl_model_") else "final save"
    return f"{kill['continued_at_step']:,} ({source})"


def mutation_test_files_text(result: Json) -> str:
    """The test files the mutants ran against: one list, or per module where the modules' lists differ."""
    by_module = result.get("test_files_by_module") or {}
    lists = {tuple(files) for module, files in by_module.items() if any(m["module"] == module for m in result["mutants"])}

    def listed(files: list[str] | tuple[str, ...]) -> str:
        return ", ".join(f"``{path}``" for path in files)

    if len(lists) <= 1:
        return listed(next(iter(lists), result["test_files"])) + "."
    parts = [f"``{module}``: {listed(files)}" for module, files in by_module.items()]
    return "per module: " + "; ".join(parts) + "."


def fault_soak_page(name: str, result: Json) -> list[str]:
    """benchmarks/fault_soak.py: an uninterrupted run against a chain of killed and continued runs, then each kill."""
    settings, reference, chain = result["settings"], result["reference"], result["chain"]
    kills = ", ".join(f"{count} {signal_name}" for signal_name, count in chain["kills_by_signal"].items())
    rows = [
        ["kills", "0", f"{chain['kills']} ({kills})"],
        [
            "kills timed to hit a checkpoint's save / saves cut short",
            "",
            f"{chain['kills_aimed_at_saves']} / {chain['saves_cut_by_a_kill']}",
        ],
        ["continued runs (``-i``)", "0", str(chain["resumes"])],
        ["files checked / corrupted", "", f"{chain['files_checked']} / {chain['files_corrupted']}"],
        ["temporary files left by SIGKILL", "", str(chain["temporary_files_left_by_sigkill"])],
        [
            f"env steps trained again per kill, max / mean (checkpoint interval {settings['save_freq']})",
            "",
            f"{chain['steps_trained_again_max']} / {chain['steps_trained_again_mean']}",
        ],
        ["updates lost per kill, max / mean", "", f"{chain['updates_lost_max']} / {chain['updates_lost_mean']}"],
        ["final step count", str(reference["steps"]), str(chain["final_steps"])],
        ["final replay buffer (transitions)", str(reference["transitions"]), str(chain["final_transitions"])],
        ["final updates", str(reference["updates"]), str(chain["final_updates"])],
        ["wall time (s)", number(reference["seconds"]), number(chain["seconds"])],
    ]
    per_kill = [
        [
            str(index),
            kill["signal"] + (" (at a save)" if kill["aimed_at_save"] else ""),
            f"{kill['started_at_step']:,}",
            f"{kill['reached_step']:,}",
            continued_text(kill),
            str(kill["steps_trained_again"]),
            str(kill["updates_lost"]),
        ]
        for index, kill in enumerate(result["kills"], 1)
    ]
    verdict = "; ".join(result["failures"]) or "no corrupted file, no kill cost more steps than the checkpoint interval"
    intro = (
        f"{settings['algo']} on {settings['env']}, {settings['steps']:,} env steps, a checkpoint every "
        f"{settings['save_freq']:,} steps; kills at a {settings['moment']} random step (mean {settings['mean_steps']} "
        f"steps after a run's start), {settings['aim_at_saves']:.0%} of them timed to hit a checkpoint's save. "
        f"{'Passed' if result['passed'] else 'Failed'}: {verdict}."
    )
    return [
        *provenance(result),
        f"Each run: ``{result['train_command']}``, continued with ``-i`` from the newest complete save.",
        "",
        intro,
        "",
        *list_table(["", "uninterrupted", "killed and continued"], rows),
        "Each kill: the step its run started at, the step it reached, the step of the save the chain continued from.",
        "",
        *list_table(
            ["kill", "signal", "run started at", "killed at", "continued at", "steps trained again", "updates lost"], per_kill
        ),
    ]


def plain_text(text: str) -> str:
    """:return: ``text`` as reStructuredText that shows it as written: backslashes, asterisks, backquotes, bars and the
    underscore that ends a word escaped (``lerp_`` would be a link)"""
    escaped = re.sub(r"([\\*`|])", r"\\\1", text)
    return re.sub(r"(?<=\w)_(?=\W|$)", r"\\_", escaped)


def mutation_page(name: str, result: Json) -> list[str]:
    """benchmarks/mutation.py: the mutation score per module, then every mutant no test killed."""
    rows = []
    for row in result["summary"]:
        score = "" if row["score"] is None else f"{row['score']:.1%}"
        without = "" if row["score_without_equivalent"] is None else f"{row['score_without_equivalent']:.1%}"
        counts = [str(row[key]) for key in ("mutants", "killed", "timeout", "survived", "not_covered", "equivalent")]
        rows.append([f"``{row['module']}``", *counts, str(row["pending"]), score, without])
    survivors = [
        [
            f"``{mutant['module'].removeprefix('sb3_tdmpc.')}:{mutant['line']}``",
            f"``{mutant['function']}``",
            f"``{mutant['original']}`` → ``{mutant['mutated']}``",
            mutant["status"],
            plain_text(mutant["equivalent"] or ""),
            plain_text(mutant.get("note") or ""),
        ]
        for mutant in result["mutants"]
        if mutant["status"] in ("survived", "not covered")
    ]
    settings = result["settings"]
    return [
        *provenance(result),
        f"Each mutant ran the tests that execute its lines (tests added since its last run first, then those that "
        "killed the most mutants of its module), "
        f"at most {number(settings['budget_s'])} s of them (their unmutated durations; tests over "
        f"{number(settings['max_test_s'])} s left out), from " + mutation_test_files_text(result),
        "",
        *list_table(
            [
                "module",
                "mutants",
                "killed",
                "timeout",
                "survived",
                "not covered",
                "equivalent",
                "not run yet",
                "score",
                "score without equivalent",
            ],
            rows,
        ),
        "The mutants that no test killed, with the reason of those that change no behaviour, and what the tests of the "
        "budget cannot see of some others:",
        "",
        *list_table(["where", "function", "mutant", "status", "equivalent because", "note"], survivors),
    ]


# The table (and plot) of each kind of results file, by the start of its name.
PAGES: dict[str, Callable[[str, Json], list[str]]] = {
    "learning_": learning_page,
    "speed_": speed_page,
    "latency_": latency_page,
    "gemm_shapes_": gemm_page,
    "conv_layout_": conv_layout_page,
    "planner_vs_prior_": planner_vs_prior_page,
    "multitask_": multitask_page,
    "adaptation_": adaptation_page,
    "compare_": compare_page,
    "pixels_": pixels_page,
    "fault_soak_": fault_soak_page,
    "mutation": mutation_page,
}
PLOTS: dict[str, Callable[[Json, Path], None]] = {
    "learning_": plot_learning,
    "adaptation_": plot_adaptation,
    "compare_": plot_compare,
    "pixels_": plot_pixels,
    REPLICATION_PREFIX: plot_replication,
}


def kind(name: str, table: dict[str, Any]) -> str | None:
    return next((prefix for prefix in table if name.startswith(prefix)), None)


def results_files(results_dir: Path) -> dict[str, Json]:
    """The results files that get a table, by name (without ``.json``)."""
    files = {}
    for path in sorted(results_dir.glob("*.json")):
        if not path.name.startswith(WITHOUT_TABLE):
            files[path.stem] = json.loads(path.read_text())
    return files


def tables(results_dir: Path) -> dict[str, str]:
    """
    :param results_dir: the folder of results files
    :return: the text of each table file (``tables/<name>.rst``), by its name
    :raises ValueError: for a results file of no known kind
    """
    files = results_files(results_dir)
    out = {}
    replication = {name: result for name, result in files.items() if name.startswith(REPLICATION_PREFIX)}
    for name, result in files.items():
        if name in replication:
            continue
        prefix = kind(name, PAGES)
        if prefix is None:
            raise ValueError(f"{name}.json: no table for this kind of results file (PAGES, or WITHOUT_TABLE).")
        lines = [f":Results file: ``benchmarks/results/{name}.json``", "", *PAGES[prefix](name, result)]
        out[f"{name}.rst"] = "\n".join(lines).rstrip() + "\n"
    out["replication.rst"] = "\n".join(replication_page(replication)).rstrip() + "\n"
    return out


def stale(results_dir: Path, pages_dir: Path) -> list[str]:
    """:return: the table files that are missing, differ from their results file or have no results file"""
    expected = tables(results_dir)
    folder = pages_dir / "tables"
    present = {path.name for path in folder.glob("*.rst")}
    differ = [name for name, text in expected.items() if not (folder / name).is_file() or (folder / name).read_text() != text]
    return sorted({*differ, *(present - set(expected))})


def write(results_dir: Path, pages_dir: Path) -> None:
    """Write every table file and plot, and remove those of results files that are gone."""
    expected = tables(results_dir)
    folder = pages_dir / "tables"
    folder.mkdir(parents=True, exist_ok=True)
    for path in folder.glob("*.rst"):
        if path.name not in expected:
            path.unlink()
    for name, text in expected.items():
        (folder / name).write_text(text)
    plots = {}
    for name, result in results_files(results_dir).items():
        prefix = kind(name, PLOTS)
        if prefix is not None:
            plots[f"{name}.png"] = (PLOTS[prefix], result)
    for path in (pages_dir / "plots").glob("*.png"):
        if path.name not in plots:
            path.unlink()
    for file_name, (plot, result) in plots.items():
        plot(result, pages_dir / "plots" / file_name)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", type=Path, default=RESULTS_DIR, help="folder of the results files")
    parser.add_argument("--pages", type=Path, default=PAGES_DIR, help="folder of the results pages")
    parser.add_argument("--check", action="store_true", help="write nothing: exit 1 if a table is missing or differs")
    args = parser.parse_args(argv)
    if args.check:
        names = stale(args.results, args.pages)
        if names:
            print(f"results tables out of date: {', '.join(names)}; run python benchmarks/results_pages.py", file=sys.stderr)
            sys.exit(1)
        print("results tables up to date")
        return
    write(args.results, args.pages)
    print(f"tables and plots written to {args.pages}")


if __name__ == "__main__":
    main()

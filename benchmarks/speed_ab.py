"""
Before/after speed comparison of two source trees of sb3_tdmpc (e.g. a ``git worktree`` of an older commit and the
working copy), robust to a machine whose speed drifts: the trees are run alternately, each run in its own process,
and every timed call is multiplied by the fp32 GEMM throughput measured right before it, which gives the work of the
call in "GEMM-GFLOP-equivalents" (lower is faster; independent of how fast the cores happen to be at that moment).

    git worktree add /tmp/base HEAD~3
    python benchmarks/speed_ab.py /tmp/base . --size 5 --rounds 3
    MUJOCO_GL=egl python benchmarks/speed_ab.py /tmp/base . --env dmc/finger-spin-pixels-v0 --fill 300

Prints the median per tree for a 1-env ``predict`` (one MPPI plan) and one gradient update of TDMPC2 on ``--env``
(``CnnPolicy`` on image observations, else ``MlpPolicy``; the replay buffer first filled with ``--fill`` random steps),
and writes JSON (default ``benchmarks/results/speed_ab.json``).
"""

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

# Runs inside a child process with the tree under test first on sys.path.
CHILD = r"""
import json, sys, time
import numpy as np, torch as th, gymnasium as gym
tree, size, repeats, env_id, fill = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], int(sys.argv[5])
sys.path.insert(0, tree)
import sb3_tdmpc
from sb3_tdmpc import TDMPC2
from stable_baselines3.common.preprocessing import is_image_space
env = gym.make(env_id)
policy = "CnnPolicy" if is_image_space(env.observation_space) else "MlpPolicy"
model = TDMPC2(policy, env, policy_kwargs=dict(model_size=size), learning_starts=fill, buffer_size=max(fill, 1000), seed=0)
model.learn(fill, log_interval=None)
model.seed_updates_done = True  # skip the one-off burst of pretraining updates (trees before 6097ae3)
model.seed_updates_completed = model.learning_starts  # (later trees)
obs = env.reset(seed=0)[0][None]
a, b = th.randn(2048, 2048), th.randn(2048, 2048)
out = {"package": sb3_tdmpc.__file__, "policy": policy}
for name, fn in [("plan", lambda: model.predict(obs)), ("update", lambda: model.train(1, model.batch_size))]:
    fn(); fn()
    work = []
    for _ in range(repeats):
        start = time.perf_counter(); th.mm(a, b); throughput = 2 * 2048**3 / (time.perf_counter() - start)
        start = time.perf_counter(); fn(); seconds = time.perf_counter() - start
        work.append(seconds * throughput / 1e9)
    out[name] = work
print(json.dumps(out))
"""


def run_tree(tree: Path, size: int, repeats: int, env_id: str, fill: int) -> dict:
    """One child process timing ``tree``: GEMM-GFLOP-equivalents of each plan and update."""
    command = [sys.executable, "-c", CHILD, str(tree), str(size), str(repeats), env_id, str(fill)]
    result = subprocess.run(command, capture_output=True, text=True, check=False)
    if result.returncode != 0:
        raise RuntimeError(f"timing {tree} failed:\n{result.stderr[-3000:]}")
    report = json.loads(result.stdout.strip().splitlines()[-1])
    if not Path(report["package"]).resolve().is_relative_to(tree.resolve()):
        raise RuntimeError(f"{tree} did not provide sb3_tdmpc (imported {report['package']}): pass a source tree root.")
    return report


def tree_label(tree: Path) -> str:
    """:return: the commit checked out in ``tree`` (``+``: with uncommitted changes), else the folder's name"""
    head = subprocess.run(["git", "-C", str(tree), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    if head.returncode != 0:
        return tree.name
    changes = subprocess.run(
        ["git", "-C", str(tree), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True
    )
    return head.stdout.strip() + ("+" if changes.stdout.strip() else "")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("trees", nargs=2, type=Path, help="two source tree roots (containing sb3_tdmpc/): before, after")
    parser.add_argument("--size", type=int, default=5, help="model size")
    parser.add_argument("--env", default="HalfCheetah-v5", help="env id (image observations: CnnPolicy)")
    parser.add_argument("--fill", type=int, default=1000, help="random steps in the replay buffer before timing")
    parser.add_argument("--rounds", type=int, default=3, help="alternating runs per tree")
    parser.add_argument("--repeats", type=int, default=9, help="timed calls per run")
    parser.add_argument("--output", type=Path, default=Path("benchmarks/results/speed_ab.json"))
    args = parser.parse_args()
    if args.trees[0].resolve() == args.trees[1].resolve():
        parser.error(f"both trees are {args.trees[0]}: pass two different source trees.")
    for tree in args.trees:
        if not (tree / "sb3_tdmpc" / "__init__.py").is_file():
            parser.error(f"{tree} is not a source tree root: {tree / 'sb3_tdmpc' / '__init__.py'} does not exist.")

    # per tree, "before" and "after" (the results file names the trees by commit, not by their paths on the machine)
    roles = dict(zip(map(str, args.trees), ("before", "after"), strict=True))
    samples: dict[str, dict[str, list[float]]] = {role: {"plan": [], "update": []} for role in roles.values()}
    for round_index in range(args.rounds):
        for tree in args.trees:
            report = run_tree(tree, args.size, args.repeats, args.env, args.fill)
            for name in ("plan", "update"):
                samples[roles[str(tree)]][name] += report[name]
            print(f"round {round_index + 1}/{args.rounds} {tree}: done", flush=True)

    before, after = samples["before"], samples["after"]
    print(f"\n{args.env}, {report['policy']}, model size {args.size}: GEMM-GFLOP-equivalents per call")
    print("(time x GEMM throughput; lower is faster),")
    print("median [quartiles] over all calls of all rounds")
    print(f"{'call':<8} {'before':>20} {'after':>20} {'change':>8}")
    summary: dict[str, dict[str, float]] = {}
    for name in ("plan", "update"):
        (b_low, b, b_high), (a_low, a, a_high) = (statistics.quantiles(x[name], n=4) for x in (before, after))
        summary[name] = {"before": b, "after": a, "change": a / b - 1}
        print(
            f"{name:<8} {b:>7.1f} [{b_low:>5.1f}, {b_high:>5.1f}] {a:>7.1f} [{a_low:>5.1f}, {a_high:>5.1f}] "
            f"{100 * (a / b - 1):>+7.1f}%"
        )
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(
        json.dumps(
            {
                "trees": [tree_label(t) for t in args.trees],
                "env": args.env,
                "policy": report["policy"],
                "size": args.size,
                "summary": summary,
                "samples": samples,
            },
            indent=2,
        )
    )
    print(f"written to {args.output}")


if __name__ == "__main__":
    main()

#!/usr/bin/env bash
# The GPU check of sb3_tdmpc in one prepared run (at most about 8 minutes on one GPU):
#   1. the CUDA-marked tests (tests/test_cuda.py: learn/predict/save/load on CUDA in float32 and bfloat16, CPU-GPU
#      agreement, compile=True with CUDA graphs for both algorithms);
#   2. benchmarks/speed.py on the device: float32 and bfloat16 eager at sizes 1 and 5; then eager beside compile=True
#      (the whole-graph plan and update with CUDA graphs) at sizes 1, 5 and 48, and beside the whole graphs without
#      CUDA graphs (compile="default") at size 5, in env steps/s against the official TD-MPC2's published throughput;
#   3. the README's first run (Pendulum-v1, zoo_hyperparams/first_run.yml) on the device: its wall time; then a 20k-step
#      dmc/cartpole-swingup-v0 training run (precision "auto") through the zoo: env steps/s and eval return;
#   4. the TD-MPC2 replication (benchmarks/replication.py: dmc/reacher-easy-v0, cup-catch, walker-walk, 3 seeds each,
#      100k steps, all 9 runs side by side) for as long as its time limit allows: the steps and eval return each run
#      reached (its log folder, $OUT/replication, can be reported later with replication.py --plot-only);
#   5. with --pixels only (its own call, 540 s): TDMPC2 beside SAC and TDMPC from pixels on dmc/finger-spin-pixels-v0
#      with the same compare command, each at its zoo entry's protocol, toward the first point of TD-MPC2's published
#      pixel curve (100k agent steps at action repeat 2), for as long as its time limit allows; then
#      benchmarks/pixels.py on the runs (pixels.json): the steps, env steps/s by phase and eval returns each run
#      reached (its log folder, $OUT/pixels, can be continued with train -i and reported again);
# then a summary table. Everything is written under $OUT (the device tool's output folder) or
# benchmarks/results/device_check/. Each step has a time limit, so the script ends in time even if a step is slow.
#
#   bash benchmarks/device_check.sh                          # on a machine with a GPU
#   bash benchmarks/device_check.sh --device cpu --quick     # dry run of every step on a CPU (tests/test_benchmarks.py)
#   bash benchmarks/device_check.sh --replication tdmpc      # only step 4, for TD-MPC (or tdmpc2), with 540 s for it
#   bash benchmarks/device_check.sh --pixels                 # only step 5, with 540 s for it
set -uo pipefail
cd "$(dirname "$0")/.."

device=cuda
quick=0
only_replication=""
only_pixels=0
while [[ $# -gt 0 ]]; do
  case "$1" in
    --device) device="$2"; shift 2 ;;
    --quick) quick=1; shift ;;
    --replication) only_replication="$2"; shift 2 ;;
    --pixels) only_pixels=1; shift ;;
    *) echo "unknown argument $1 (use --device cuda|cpu, --quick, --replication tdmpc|tdmpc2, --pixels)"; exit 2 ;;
  esac
done
replication_algo=${only_replication:-tdmpc2}
out="${OUT:-benchmarks/results/device_check}"
mkdir -p "$out"
export MUJOCO_GL="${MUJOCO_GL:-egl}" PYTHONUNBUFFERED=1
python=${PYTHON:-python}
$python -c "import torch; print('torch', torch.__version__, '| cuda', torch.cuda.is_available(), '|', torch.cuda.get_device_name() if torch.cuda.is_available() else 'no GPU')" | tee "$out/device.txt"

if [[ $quick == 1 ]]; then
  sizes=(1); repeats=1; learn_steps=1; train_steps=300; eval_freq=300; eval_episodes=1
  train_params=(learning_starts:100 "policy_kwargs:dict(model_size=1)" num_samples:32 num_elites:8 num_pi_trajs:4 iterations:2 batch_size:32)
  replication_args=(--tasks reacher-easy --seeds 1 --steps 200 --eval-freq 100 --eval-episodes 1 --jobs 1
    --algo-args "$replication_algo" "-params ${train_params[*]} buffer_size:1000")
  limits=(120 240 0 240 240 150 240)  # tests, speed, compile (skipped: minutes on a CPU), training, replication, first run, pixels
  compile_sizes=(1)
  first_run_extra=(-n 150 -params "${train_params[@]}")
  pixel_args=(-n 40 --eval-freq 40 --eval-episodes 1
    --algo-args tdmpc2 "-params learning_starts:20 policy_kwargs:dict(model_size=1,num_channels=8) num_samples:16 num_elites:4 num_pi_trajs:2 iterations:1 horizon:2 batch_size:4 buffer_size:500"
    --algo-args sac "-params learning_starts:20 batch_size:4 buffer_size:500"
    --algo-args tdmpc "-params learning_starts:20 policy_kwargs:dict(latent_dim=16,mlp_dim=32,num_channels=4) num_samples:16 num_elites:4 iterations:1 horizon:2 batch_size:4 buffer_size:500")
  pixel_train_args="--env-kwargs task_kwargs:dict(time_limit=0.8)"  # episodes of 40 env steps (20 agent steps)
else
  sizes=(1 5); repeats=5; learn_steps=20; train_steps=20000; eval_freq=5000; eval_episodes=3
  train_params=()
  replication_args=(--seeds 3 --jobs 9)
  limits=(60 80 180 90 120 40 0)  # 570 s in all: within one 10-minute call of the device tool
  compile_sizes=(1 5 48)
  first_run_extra=()
  pixel_args=(-n 100000 --eval-freq 2500 --eval-episodes 3)  # 200k env steps, an evaluation every 5k
  pixel_train_args=""
fi
if [[ -n $only_replication ]]; then
  limits=(0 0 0 0 540 0 0)
fi
if [[ $only_pixels == 1 ]]; then
  limits=(0 0 0 0 0 0 $([[ $quick == 1 ]] && echo 300 || echo 540))
fi

tests_status=skipped; train_status=skipped; train_seconds=1; first_run_status=skipped; first_run_seconds=1
if [[ ${limits[0]} -gt 0 ]]; then
echo "== 1. CUDA-marked tests"
timeout "${limits[0]}" $python -m pytest tests/test_cuda.py -m cuda -q -p no:cacheprovider 2>&1 | tee "$out/tests.log" | tail -5
tests_status=${PIPESTATUS[0]}

echo "== 2. speed ($device): float32 and bfloat16 eager"
timeout "${limits[1]}" $python benchmarks/speed.py --devices "$device" --sizes "${sizes[@]}" --repeats "$repeats" \
  --learn-steps "$learn_steps" --output "$out/speed_{device}.json" 2>&1 | grep -v Warning | tee "$out/speed.log" | tail -14
if [[ ${limits[2]} -gt 0 ]]; then
  echo "== 2b. speed ($device): eager beside compile=True (CUDA graphs), sizes ${compile_sizes[*]}"
  timeout "$((limits[2] * 2 / 3))" $python benchmarks/speed.py --devices "$device" --sizes "${compile_sizes[@]}" \
    --precisions float32 --repeats "$repeats" --learn-steps "$learn_steps" --compile \
    --output "$out/speed_{device}.json" 2>&1 | grep -v Warning | tee "$out/speed_compile.log" | tail -12
  echo "== 2c. speed ($device): eager beside the whole graphs without CUDA graphs (compile='default'), size 5"
  timeout "$((limits[2] / 3))" $python benchmarks/speed.py --devices "$device" --sizes 5 --precisions float32 \
    --repeats "$repeats" --learn-steps "$learn_steps" --compile default \
    --output "$out/speed_{device}.json" 2>&1 | grep -v Warning | tee "$out/speed_compile_default.log" | tail -8
else
  echo "== 2b. compile=True skipped in --quick mode (it compiles for minutes on a CPU)"
fi

echo "== 3a. the first run of the README on $device"
start=$(date +%s)
timeout "${limits[5]}" $python -m sb3_tdmpc.train --algo tdmpc2 --env Pendulum-v1 -conf zoo_hyperparams/first_run.yml \
  --seed 0 --device "$device" -f "$out/first_run" "${first_run_extra[@]}" > "$out/first_run.log" 2>&1
first_run_status=$?
first_run_seconds=$(($(date +%s) - start))
tail -2 "$out/first_run.log"

echo "== 3b. training: dmc/cartpole-swingup-v0, $train_steps steps, precision auto, on $device"
start=$(date +%s)
timeout "${limits[3]}" $python -m sb3_tdmpc.train --algo tdmpc2 --env dmc/cartpole-swingup-v0 -n "$train_steps" \
  --eval-freq "$eval_freq" --eval-episodes "$eval_episodes" --device "$device" -f "$out/logs" --seed 0 \
  -params precision:"'auto'" "${train_params[@]}" > "$out/train.log" 2>&1
train_status=$?
train_seconds=$(($(date +%s) - start))
tail -3 "$out/train.log"
fi

replication_status=skipped
if [[ ${limits[4]} -gt 0 ]]; then
echo "== 4. $replication_algo replication on $device (stops at its time limit: ${limits[4]} s)"
timeout "${limits[4]}" $python benchmarks/replication.py --algo "$replication_algo" --baselines "${replication_args[@]}" \
  -f "$out/replication" --train-args "--device $device" --output "$out/replication.json" > "$out/replication.log" 2>&1
replication_status=$?
tail -4 "$out/replication.log"
fi

pixels_status=skipped; pixels_seconds=1
if [[ ${limits[6]} -gt 0 ]]; then
echo "== 5. TDMPC2, SAC and TDMPC from pixels on $device: dmc/finger-spin-pixels-v0 (stops at its time limit: ${limits[6]} s)"
start=$(date +%s)
timeout "${limits[6]}" $python -m sb3_tdmpc.compare --algos tdmpc2 sac tdmpc --env dmc/finger-spin-pixels-v0 --seeds 1 \
  --jobs 3 "${pixel_args[@]}" -f "$out/pixels" --train-args "--device $device $pixel_train_args" -o "$out/pixels/compare" \
  > "$out/pixels.log" 2>&1
pixels_status=$?
pixels_seconds=$(($(date +%s) - start))
$python benchmarks/pixels.py --env dmc/finger-spin-pixels-v0 --algos tdmpc2 sac tdmpc -f "$out/pixels" \
  --conditions "the three runs side by side on one $device" --output "$out/pixels.json" >> "$out/pixels.log" 2>&1
tail -8 "$out/pixels.log"
fi

echo "== summary"
$python - "$out" "$device" "$tests_status" "$train_status" "$train_seconds" "$train_steps" "$replication_status" \
  "$replication_algo" "$first_run_status" "$first_run_seconds" "$pixels_status" "$pixels_seconds" <<'EOF'
import json, sys
from pathlib import Path

import numpy as np

out, device, tests_status, train_status, seconds, steps, replication_status, replication_algo = sys.argv[1:9]
first_run_status, first_run_seconds, pixels_status, pixels_seconds = sys.argv[9:]
rows = []
if tests_status != "skipped":
    rows.append(("CUDA tests", "passed" if tests_status == "0" else f"exit status {tests_status} (see tests.log)"))
# The official TD-MPC2 (torch.compile with CUDA graphs, default 5M-parameter model) trains 1M steps in about 1.5 h on
# an RTX 3090 (its README): about 185 env steps/s, plan and update in each step.
OFFICIAL_STEPS_PER_S = 185.0
for name in (f"speed_{device}.json", f"speed_{device}_compile.json", f"speed_{device}_compile_default.json"):
    path = Path(out) / name
    if not path.exists():
        continue
    report = json.loads(path.read_text())
    setting = report["compile"]
    for size, result in report["sizes"].items():
        for variant, calls in result["precisions"].items():
            if variant.endswith(" compiled"):
                cuda_graphs = setting in (True, "true") and device == "cuda"
                variant += " (CUDA graphs)" if cuda_graphs else " (inductor)" if setting in (True, "true") else f" ({setting})"
            else:
                variant += " eager" + (" (beside compile)" if setting else "")
            cells = [f"{calls[c]['median_ms']:.1f} ms" for c in ("predict_1", "update")]
            steps_per_s = calls["learn_step"]["steps_per_s"]
            versus = f", {steps_per_s / OFFICIAL_STEPS_PER_S:.2f} x official" if size == "5" else ""
            rows.append((f"size {size} {variant}", f"plan {cells[0]}, update {cells[1]}, learn {steps_per_s:.1f} env steps/s{versus}"))
        for precision, times in result.get("compile_s", {}).items():
            rows.append((f"size {size} {precision} compile time ({setting})", f"plan {times['plan']} s, update {times['update']} s"))
rows.append(("official TD-MPC2, size 5 (published)", f"about {OFFICIAL_STEPS_PER_S:.0f} env steps/s on an RTX 3090 (1M steps in about 1.5 h)"))
if first_run_status != "skipped":
    state = "finished" if first_run_status == "0" else f"stopped (exit {first_run_status}, see first_run.log)"
    rows.append(("first run (README)", f"{state} in {first_run_seconds} s wall"))
evaluations = sorted(Path(out, "logs").glob("tdmpc2/*/evaluations.npz"))
data = np.load(evaluations[-1]) if evaluations else None
if train_status != "skipped":
    if train_status == "0":
        status, done = "finished", int(steps)
    else:  # killed by its time limit: the last evaluation tells how far it got
        status = f"stopped by its time limit (exit {train_status}, see train.log)"
        done = int(data["timesteps"][-1]) if data is not None and len(data["timesteps"]) else 0
    status += f"; {done} of {steps} env steps in {seconds} s wall ({done / int(seconds):.1f} env steps/s incl. evaluations)"
    rows.append(("training", status))
    curve = ", ".join(f"step {int(t)}: {r.mean():.0f}" for t, r in zip(data["timesteps"], data["results"])) if data is not None else ""
    rows.append(("training eval return", curve or "no evaluation finished"))
if replication_status != "skipped":
    replication = "finished" if replication_status == "0" else f"stopped by its time limit (exit {replication_status})"
    rows.append(("replication", replication + ", see replication.log"))
    for path in sorted(Path(out, "replication").glob(f"{replication_algo}/*/evaluations.npz")):
        with np.load(path) as log:
            last = f"step {int(log['timesteps'][-1])}: {log['results'][-1].mean():.0f}" if len(log["timesteps"]) else "none"
        rows.append((f"replication {path.parent.name}", f"last evaluation {last}"))
if pixels_status != "skipped":
    pixels = "finished" if pixels_status == "0" else f"stopped by its time limit (exit {pixels_status})"
    rows.append(("pixels", f"{pixels} after {pixels_seconds} s wall, see pixels.log and pixels.json"))
    report = json.loads(Path(out, "pixels.json").read_text()) if Path(out, "pixels.json").is_file() else {"runs": {}}
    for algo, run in report["runs"].items():
        speed = run["throughput"]["training_env_steps_per_s"]
        speed = "no training episode timed" if speed is None else f"training {speed:.1f} env steps/s"
        last = "none"
        if run["eval_steps"]:
            last = f"agent step {run['eval_steps'][-1]}: {run['eval_returns'][-1]:.0f}"
        rows.append((f"pixels {algo}", f"{run['agent_steps']} agent steps ({speed}), last evaluation {last}"))
width = max(len(name) for name, _ in rows)
for name, value in rows:
    print(f"{name:<{width}}  {value}")
(Path(out) / "summary.txt").write_text("\n".join(f"{name:<{width}}  {value}" for name, value in rows) + "\n")
EOF

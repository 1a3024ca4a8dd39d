"""
``python -m sb3_tdmpc.compare --ray-address``: the runs of a grid as Ray tasks, on a real cluster of two nodes on this
machine (a head node and a worker node, one CPU each, started with ``ray start`` on 127.0.0.1), checked against the
``--jobs`` run of the same grid; a run whose node is killed is retried and continues from its checkpoint. The flags and
the bookkeeping (finished runs skipped, Ray not imported without ``--ray-address``) are checked without a cluster.
"""

import os
import re
import secrets
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml

from sb3_tdmpc import compare, distributed
from tests.test_compare import write_zoo_run
from tests.test_zoo import SAC_TINY, TDMPC2_TINY, run_module

HAS_RAY = shutil.which("ray", path=str(Path(sys.executable).parent)) is not None
needs_ray = pytest.mark.skipif(not HAS_RAY, reason='needs Ray: pip install "sb3-tdmpc[distributed]"')
ENV_ID = "Pendulum-v1"
# 2 algorithms x 2 seeds of a few hundred steps.
# (TD-MPC2 first: the two runs that start first train long enough for both to be under way when the worker node dies.)
GRID = ["--algos", "tdmpc2", "sac", "--env", ENV_ID, "--seeds", "2", "-n", "100", "--eval-freq", "50"]
GRID += ["--eval-episodes", "1", "-f", "logs", "--verbose", "0"]
GRID += ["--algo-args", "tdmpc2", shlex.join(TDMPC2_TINY), "--algo-args", "sac", shlex.join(SAC_TINY)]
ALGOS = ("tdmpc2", "sac")
# What a run of the cluster adds to the files of a zoo run.
RAY_FILES = {distributed.RUN_RECORD, distributed.RUN_LOG}


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


class LocalCluster:
    """
    A Ray cluster of a head node and a worker node on 127.0.0.1, one CPU each, each node in a process group of its own
    (so that the worker node can be killed alone, and the whole cluster stopped without touching other Ray processes).
    """

    def __init__(self) -> None:
        self.port = free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.temp_dir = tempfile.mkdtemp(prefix="ray")  # short: Ray's socket paths must fit in 107 characters
        token = secrets.token_hex(32)
        self.env = {**os.environ, "RAY_AUTH_TOKEN": token, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl", "MPLBACKEND": "Agg"}
        self.ray = str(Path(sys.executable).parent / "ray")
        self.common = ["--num-cpus", "1", "--num-gpus", "0", "--node-ip-address", "127.0.0.1", "--disable-usage-stats"]
        head = [
            "--head",
            "--port",
            str(self.port),
            "--ray-client-server-port",
            str(free_port()),
            "--include-dashboard",
            "false",
        ]
        self.head = self.start_node(*head)
        self.worker: int | None = None
        self.ensure_worker()

    def start_node(self, *arguments: str) -> int:
        """:return: the process group of the node's processes (the ``ray start`` process's id)"""
        process = subprocess.Popen(
            [self.ray, "start", *arguments, *self.common, "--temp-dir", self.temp_dir],
            env=self.env,
            start_new_session=True,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        output = process.communicate(timeout=180)[0]
        assert process.returncode == 0, output[-3000:]
        return process.pid

    def ensure_worker(self) -> None:
        """Start the worker node, unless it runs."""
        if self.worker is None:
            self.worker = self.start_node("--address", self.address)

    def kill_worker(self) -> None:
        """Kill the worker node at once, as a machine that goes down."""
        assert self.worker is not None
        os.killpg(self.worker, signal.SIGKILL)
        self.worker = None

    def stop(self) -> None:
        for group in (self.worker, self.head):
            if group is not None:
                try:
                    os.killpg(group, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        shutil.rmtree(self.temp_dir, ignore_errors=True)


@pytest.fixture(scope="module")
def ray_cluster() -> Iterator[LocalCluster]:
    if not HAS_RAY:
        pytest.skip('needs Ray: pip install "sb3-tdmpc[distributed]"')
    cluster = LocalCluster()
    try:
        yield cluster
    finally:
        cluster.stop()


def compare_in(folder: Path, *arguments: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """Run the compare command in ``folder`` (created), with the cluster's token in its environment."""
    folder.mkdir(parents=True, exist_ok=True)
    command = [sys.executable, "-m", "sb3_tdmpc.compare", *arguments]
    result = subprocess.run(command, cwd=folder, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, f"{result.stdout[-4000:]}\n{result.stderr[-4000:]}"
    return result


def run_files(folder: Path) -> dict[str, set[str]]:
    """:return: the files of each run folder of a log folder (``<algo>/<env>_<id>``), relative to the run folder"""
    runs = sorted(path for algo in ALGOS for path in (folder / algo).glob(f"{ENV_ID}_*") if path.is_dir())
    return {
        run.relative_to(folder).as_posix(): {path.relative_to(run).as_posix() for path in run.rglob("*") if path.is_file()}
        for run in runs
    }


def table(folder: Path) -> list[list[str]]:
    """:return: the cells of the table of the compare output in a log folder"""
    (results,) = folder.glob("compare/*/results.md")
    rows = [line for line in results.read_text().splitlines() if line.startswith("|")]
    return [[cell.strip() for cell in row.split("|")[1:-1]] for row in rows]


def assert_every_cell_filled(cells: list[list[str]]) -> None:
    ours = [row for row in cells[2:] if row[0] in ALGOS]
    assert [row[:2] for row in ours] == [[algo, "2"] for algo in ALGOS]
    assert all(re.fullmatch(r"-?\d+\.\d \[-?\d+\.\d, -?\d+\.\d\]", cell) for row in ours for cell in row[2:]), ours


@needs_ray
def test_grid_on_the_cluster_is_the_jobs_grid(ray_cluster: LocalCluster, tmp_path: Path, monkeypatch, capsys):
    ray_cluster.ensure_worker()
    (tmp_path / "jobs").mkdir()
    run_module("sb3_tdmpc.compare", *GRID, "--jobs", "2", cwd=tmp_path / "jobs")
    # Through Ray's object store, as from nodes that do not see the log folder.
    on_ray = [*GRID, "--ray-address", ray_cluster.address, "--ray-local-runs"]
    result = compare_in(tmp_path / "ray", *on_ray, env=ray_cluster.env)
    assert result.stdout.count("trained on") == 4

    local_runs, ray_runs = run_files(tmp_path / "jobs" / "logs"), run_files(tmp_path / "ray" / "logs")
    expected = [f"{algo}/{ENV_ID}_{run_id}" for algo in sorted(ALGOS) for run_id in (1, 2)]
    assert sorted(local_runs) == sorted(ray_runs) == expected
    for run, files in local_runs.items():
        assert ray_runs[run] == files | RAY_FILES, run
    local_table, ray_table = table(tmp_path / "jobs" / "logs"), table(tmp_path / "ray" / "logs")
    assert [row[:2] for row in ray_table] == [row[:2] for row in local_table] and ray_table[0] == local_table[0]
    assert_every_cell_filled(ray_table)
    assert not (tmp_path / "ray" / "logs" / distributed.STAGING_FOLDER).exists()

    records = [yaml.safe_load((tmp_path / "ray" / "logs" / run / distributed.RUN_RECORD).read_text()) for run in ray_runs]
    assert {(record["algo"], record["seed"]) for record in records} == {(a, s) for a in ALGOS for s in (0, 1)}
    nodes = {attempt["node"] for record in records for attempt in record["attempts"]}
    assert len(nodes) == 2, f"the runs did not spread over both nodes: {nodes}"

    # The same command again: every run is finished, none is trained (Ray is not even reached).
    monkeypatch.chdir(tmp_path / "ray")
    monkeypatch.setattr(distributed, "import_ray", lambda: pytest.fail("Ray reached although every run is finished"))
    compare.main(on_ray)
    assert capsys.readouterr().out.count("skipped") == 4
    assert sorted(run_files(tmp_path / "ray" / "logs")) == sorted(ray_runs)


def staged_checkpoints(log_folder: Path) -> set[Path]:
    """:return: the runs under way that hold a checkpoint with its replay buffer"""
    staged = log_folder / distributed.STAGING_FOLDER
    runs = {path.parent for path in staged.glob("*/*/*/*/rl_model_replay_buffer_*_steps.pkl")}
    return {run for run in runs if not (run / f"{ENV_ID}.zip").exists()}


@needs_ray
def test_a_run_whose_node_dies_continues_from_its_checkpoint(ray_cluster: LocalCluster, tmp_path: Path):
    ray_cluster.ensure_worker()
    logs = tmp_path / "logs"
    arguments = [*GRID, "--ray-address", ray_cluster.address, "--train-args", "--save-freq 20 --save-replay-buffer"]
    command = [sys.executable, "-m", "sb3_tdmpc.compare", *arguments]
    with open(tmp_path / "compare.log", "w") as output:
        process = subprocess.Popen(command, cwd=tmp_path, env=ray_cluster.env, stdout=output, stderr=subprocess.STDOUT)
        deadline = time.time() + 300
        # Both nodes train a run; once each run has a checkpoint, the worker node goes down.
        while len(staged_checkpoints(logs)) < 2 and process.poll() is None and time.time() < deadline:
            time.sleep(0.2)
        ray_cluster.kill_worker()
        returncode = process.wait(timeout=400)
    log = (tmp_path / "compare.log").read_text()
    assert returncode == 0, log[-6000:]
    assert log.count("trained on") == 4
    assert_every_cell_filled(table(logs))

    records = {run: yaml.safe_load((logs / run / distributed.RUN_RECORD).read_text()) for run in run_files(logs)}
    assert len(records) == 4
    resumed = [run for run, record in records.items() if len(record["attempts"]) == 2]
    assert len(resumed) == 1, records
    (run,) = resumed
    step = records[run]["attempts"][1]["resumed_from_step"]
    assert 0 < step < 100
    with np.load(logs / run / "evaluations.npz") as evaluations:
        np.testing.assert_array_equal(evaluations["timesteps"], [50, 100])  # the whole schedule, before and after
    settings = compare.run_settings(logs / run)
    assert settings["n_timesteps"] == 100 and settings["seed"] == records[run]["seed"]
    assert (logs / run / f"{ENV_ID}.zip").is_file() and list((logs / run).glob("interrupted_1.*.monitor.csv"))
    assert "continued from the checkpoint at step" in (logs / run / distributed.RUN_LOG).read_text()
    assert not (logs / distributed.STAGING_FOLDER).exists()


def test_ray_settings_need_ray_address(capsys):
    for flags, message in [
        (["--cpus-per-run", "2"], "--cpus-per-run set how runs use a Ray cluster: give --ray-address too"),
        (["--max-retries", "1", "--ray-local-runs"], "--max-retries, --ray-local-runs set how runs use a Ray cluster"),
    ]:
        with pytest.raises(SystemExit):
            compare.parse_args(["--env", ENV_ID, *flags])
        assert message in capsys.readouterr().err
    assert compare.parse_args(["--env", ENV_ID]).ray_address is None


@needs_ray
def test_ray_settings_are_checked(capsys):
    for flags, message in [
        (["--jobs", "2"], "--jobs is for this machine"),
        (["--plot-only"], "--plot-only trains nothing"),
        (["--cpus-per-run", "0"], "--cpus-per-run must be > 0"),
        (["--gpus-per-run", "-1"], "--gpus-per-run >= 0"),
    ]:
        with pytest.raises(SystemExit):
            compare.parse_args(["--env", ENV_ID, "--ray-address", "local", *flags])
        assert message in capsys.readouterr().err
    args = compare.parse_args(["--env", ENV_ID, "--ray-address"])
    assert (args.ray_address, args.cpus_per_run, args.gpus_per_run, args.max_retries) == ("auto", 1.0, 0.0, 3)
    assert compare.train_command(args, "sac", 0)[-2:] == ["--num-threads", "1"]


def test_ray_address_without_ray_says_how_to_install(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray fails, as where it is not installed
    with pytest.raises(ImportError, match=re.escape('pip install "sb3-tdmpc[distributed]"')):
        distributed.import_ray()
    find_spec = compare.importlib.util.find_spec
    monkeypatch.setattr(compare.importlib.util, "find_spec", lambda name: None if name == "ray" else find_spec(name))
    with pytest.raises(SystemExit):
        compare.parse_args(["--env", ENV_ID, "--ray-address", "local"])
    assert '--ray-address needs Ray: pip install "sb3-tdmpc[distributed]"' in capsys.readouterr().err


def test_without_ray_address_ray_is_not_imported(tmp_path: Path):
    for run_id in (1, 2):
        write_zoo_run(tmp_path / "logs", "sac", run_id, [-1500.0, -800.0], seed=run_id)
    script = (
        "import sys\nfrom sb3_tdmpc import compare\n"
        f"compare.main(['--algos', 'sac', '--env', '{ENV_ID}', '--seeds', '2', '-f', 'logs', '--plot-only'])\n"
        "assert 'ray' not in sys.modules, 'ray was imported'\n"
    )
    env = {**os.environ, "MPLBACKEND": "Agg"}
    result = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-3000:]


def test_finished_runs_are_recognised_by_their_command(tmp_path: Path, monkeypatch):
    args = compare.parse_args(["--algos", "sac", "--env", ENV_ID, "--seeds", "2", "-f", str(tmp_path / "logs")])
    grid = [distributed.GridRun("sac", seed, compare.train_command(args, "sac", seed)) for seed in (0, 1)]
    for run_id, run in enumerate(grid, start=1):
        folder = write_zoo_run(tmp_path / "logs", "sac", run_id, [-1000.0], seed=run.seed)
        (folder / f"{ENV_ID}.zip").write_bytes(b"")
        # trained elsewhere, with another Python, log folder and thread count: the same run
        command = ["/opt/python", *run.command[1:], "--num-threads", "4"]
        command[command.index("-f") + 1] = "/elsewhere/logs"
        (folder / distributed.RUN_RECORD).write_text(yaml.safe_dump({"command": distributed.run_key(command)}))
    monkeypatch.setattr(distributed, "import_ray", lambda: pytest.fail("Ray reached although every run is finished"))
    options = distributed.RayOptions("local")
    runs = distributed.train_grid(grid, tmp_path / "logs", ENV_ID, options)
    assert runs == {
        ("sac", 0): tmp_path / "logs" / "sac" / f"{ENV_ID}_1",
        ("sac", 1): tmp_path / "logs" / "sac" / f"{ENV_ID}_2",
    }
    # another budget is another run
    other = compare.train_command(compare.parse_args(["--algos", "sac", "--env", ENV_ID, "-n", "5"]), "sac", 0)
    assert distributed.finished_run(tmp_path / "logs", distributed.GridRun("sac", 0, other), ENV_ID) is None


def test_monitor_of_an_interrupted_run_ends_at_its_checkpoint(tmp_path: Path):
    monitor = tmp_path / "0.monitor.csv"
    monitor.write_text('#{"t_start": 1.0, "env_id": "Pendulum-v1"}\nr,l,t\n-1.0,200,0.5\n-2.0,200,1.0\n-3.0,200,1.5\n')
    assert distributed.trimmed_monitor(monitor, 450).splitlines()[2:] == ["-1.0,200,0.5", "-2.0,200,1.0"]
    assert distributed.trimmed_monitor(monitor, 100).splitlines() == ['#{"t_start": 1.0, "env_id": "Pendulum-v1"}', "r,l,t"]


# Stands in for the train command: writes a zoo run folder with a checkpoint into its -f folder.
FAKE_TRAIN = """
import pathlib, sys
arguments = sys.argv[1:]
run = pathlib.Path(arguments[arguments.index("-f") + 1]) / "sac" / "Pendulum-v1_1"
(run / "Pendulum-v1").mkdir(parents=True)
checkpoint = ("rl_model_10_steps.zip", "rl_model_replay_buffer_10_steps.pkl")
for name in ("evaluations.npz", "0.monitor.csv", "Pendulum-v1.zip", *checkpoint):
    (run / name).write_text(name)
(run / "Pendulum-v1" / "args.yml").write_text("")
print("trained on the fake node")
"""


def test_a_run_from_a_node_without_the_log_folder_comes_back_without_checkpoints(tmp_path: Path):
    run = distributed.GridRun("sac", 0, [sys.executable, "-c", FAKE_TRAIN, "--algo", "sac", "-f", "logs"])
    task = distributed.RunTask(run, ENV_ID, str(tmp_path / "logs"), token=None, cwd=str(tmp_path))
    result = distributed.train_run(task)
    assert set(result) == {"archive", "node"}
    placed = distributed.place_run(result, tmp_path / "logs", "sac", ENV_ID)
    assert placed == tmp_path / "logs" / "sac" / f"{ENV_ID}_1"
    files = {path.relative_to(placed).as_posix() for path in placed.rglob("*") if path.is_file()}
    assert files == {"evaluations.npz", "0.monitor.csv", f"{ENV_ID}.zip", f"{ENV_ID}/args.yml"} | RAY_FILES
    assert "trained on the fake node" in (placed / distributed.RUN_LOG).read_text()
    assert distributed.finished_run(tmp_path / "logs", run, ENV_ID) == placed


def test_a_failing_train_command_is_an_error_with_its_output(tmp_path: Path):
    failing = [sys.executable, "-c", "print('no such env'); raise SystemExit(3)", "-f", "logs"]
    task = distributed.RunTask(distributed.GridRun("sac", 0, failing), ENV_ID, str(tmp_path), token=None, cwd=str(tmp_path))
    with pytest.raises(RuntimeError, match=r"(?s)Training run failed \(exit code 3\).*no such env"):
        distributed.train_run(task)

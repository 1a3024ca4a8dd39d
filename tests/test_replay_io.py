"""Atomic model and replay buffer saves (sb3_tdmpc.common.replay_io)."""

import copy
import io
import os
import pickle

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.save_util import save_to_pkl

from sb3_tdmpc import TDMPC2
from tests.conftest import small_kwargs


def buffer_state(buffer) -> dict:
    """Copies of everything a buffer stores: arrays (dicts of arrays for Dict observations), counters and flags."""
    return {
        name: copy.deepcopy(value)
        for name, value in vars(buffer).items()
        if isinstance(value, np.ndarray | dict | int | float | bool)
    }


def collected_model(env: gym.Env, policy: str = "MlpPolicy", **overrides) -> TDMPC2:
    """A model whose 50-transition buffer has wrapped around (60 random seed steps, no update: fast)."""
    model = TDMPC2(policy, env, seed=0, **small_kwargs(buffer_size=50, learning_starts=100, **overrides))
    model.learn(60)
    buffer = model.replay_buffer
    # SB3's seed phase stores no planner statistics: make them distinct values that a round trip must keep
    rng = np.random.default_rng(1)
    buffer.planner_means[:] = rng.normal(size=buffer.planner_means.shape)
    buffer.planner_stds[:] = rng.uniform(0.1, 2.0, size=buffer.planner_stds.shape)
    assert buffer.full and buffer.pos == 10
    return model


def short_pendulum() -> gym.Env:
    return gym.wrappers.TimeLimit(gym.make("Pendulum-v1"), max_episode_steps=25)


@pytest.fixture
def pendulum_model() -> TDMPC2:
    return collected_model(short_pendulum())


def files_in(folder) -> list[str]:
    return sorted(os.listdir(folder))


@pytest.mark.parametrize("error", [KeyboardInterrupt(), OSError(28, "No space left on device")])
def test_interrupted_replay_buffer_save_keeps_previous_file(pendulum_model, tmp_path, monkeypatch, error):
    model = pendulum_model
    path = tmp_path / "replay_buffer.pkl"
    model.save_replay_buffer(path)
    good_bytes = path.read_bytes()
    good_state = buffer_state(model.replay_buffer)
    model.replay_buffer.reset()

    real_dump = pickle.dump
    writes = []

    def dump_half_then_fail(obj, file, protocol=None):
        data = pickle.dumps(obj, protocol=protocol)
        file.write(data[: len(data) // 2])
        file.flush()
        writes.append((file.name, os.path.getsize(file.name), files_in(tmp_path)))
        raise error

    monkeypatch.setattr(pickle, "dump", dump_half_then_fail)
    with pytest.raises(type(error)):
        model.save_replay_buffer(path)
    monkeypatch.setattr(pickle, "dump", real_dump)

    # Half of the new pickle did reach the disk, in another file of the same folder
    ((written_to, written_size, listing),) = writes
    assert os.path.dirname(written_to) == str(tmp_path) and os.path.basename(written_to) != path.name
    assert written_size > 1000 and len(listing) == 2
    assert files_in(tmp_path) == ["replay_buffer.pkl"]
    assert path.read_bytes() == good_bytes
    model.load_replay_buffer(path, truncate_last_traj=False)
    np.testing.assert_equal(buffer_state(model.replay_buffer), good_state)


def test_interrupted_model_save_keeps_previous_file(tmp_path, monkeypatch, pendulum):
    model = TDMPC2("MlpPolicy", pendulum, **small_kwargs())
    model.policy.world_model.q_scale.fill_(2.5)
    model.save(str(tmp_path / "model"))
    path = tmp_path / "model.zip"
    good_bytes = path.read_bytes()
    model.policy.world_model.q_scale.fill_(7.0)

    real_save = th.save
    writes = []

    def save_half_then_interrupt(obj, file, *args, **kwargs):
        buffer = io.BytesIO()
        real_save(obj, buffer, *args, **kwargs)
        file.write(buffer.getvalue()[: buffer.tell() // 2])
        writes.append(files_in(tmp_path))
        raise KeyboardInterrupt

    monkeypatch.setattr(th, "save", save_half_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        model.save(path)
    monkeypatch.setattr(th, "save", real_save)

    (listing,) = writes
    assert len(listing) == 2 and "model.zip" in listing  # the new zip was written beside the old one
    assert files_in(tmp_path) == ["model.zip"]
    assert path.read_bytes() == good_bytes
    assert TDMPC2.load(path).policy.world_model.q_scale.item() == 2.5

    model.save(path)
    assert files_in(tmp_path) == ["model.zip"]
    assert TDMPC2.load(path).policy.world_model.q_scale.item() == 7.0


def test_sb3_path_conventions(pendulum_model, tmp_path):
    model = pendulum_model
    state = buffer_state(model.replay_buffer)
    with pytest.warns(UserWarning, match="does not exist. Will create it"):
        model.save_replay_buffer(str(tmp_path / "new" / "buffer"))
    assert files_in(tmp_path / "new") == ["buffer.pkl"]

    (tmp_path / "folder.pkl").mkdir()
    with pytest.warns(UserWarning, match="is a folder. Will save instead to"):
        model.save_replay_buffer(tmp_path / "folder.pkl")
    assert (tmp_path / "folder.pkl_2").is_file()

    # A symbolic link is written through, as SB3's open(..., "wb") does
    (tmp_path / "target.pkl").write_bytes(b"old")
    (tmp_path / "link.pkl").symlink_to(tmp_path / "target.pkl")
    model.save_replay_buffer(tmp_path / "link.pkl")
    assert (tmp_path / "link.pkl").is_symlink() and (tmp_path / "target.pkl").read_bytes() != b"old"

    # New files get the permissions SB3 would give them (not the private ones of a typical temporary file)
    save_to_pkl(tmp_path / "by_sb3.pkl", model.replay_buffer)
    assert (tmp_path / "new" / "buffer.pkl").stat().st_mode == (tmp_path / "by_sb3.pkl").stat().st_mode

    # File objects are written directly and left open, as SB3 does
    stream = io.BytesIO()
    model.save_replay_buffer(stream)
    assert not stream.closed and stream.tell() > 0
    stream.seek(0)
    model.replay_buffer.reset()
    model.load_replay_buffer(stream, truncate_last_traj=False)
    np.testing.assert_equal(buffer_state(model.replay_buffer), state)
    model.save(tmp_path / "new" / "model")
    assert files_in(tmp_path / "new") == ["buffer.pkl", "model.zip"]
    assert not [name for name in os.listdir(tmp_path) if name.endswith(".tmp")]

"""Adapting a trained multitask TDMPC2 to a task it has not seen (adapt_to_task)."""

import inspect
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_tdmpc import TDMPC2
from sb3_tdmpc.envs import make_multitask_vec_env
from sb3_tdmpc.tdmpc2.adaptation import EMBEDDING_KEY, adapted_model
from tests.conftest import small_kwargs

TASKS = ["Pendulum-v1", "Reacher-v5"]  # observations 3 and 10, actions 1 and 2
NEW_TASK = "InvertedPendulum-v5"  # observation 4, action 1, 1000 steps: fits in the padded 10 and 2
# (it can terminate, which the trained model, without a termination head, cannot see: the last test pins the warning)
pytestmark = pytest.mark.filterwarnings("ignore:adapt_to_task.*no termination head:UserWarning")


@pytest.fixture(scope="module")
def trained():
    env = make_multitask_vec_env(TASKS, seed=0)
    model = TDMPC2("MultiInputPolicy", env, seed=0, **small_kwargs(learning_starts=30))
    model.learn(60)
    yield model
    env.close()


def renormed(rows: th.Tensor) -> th.Tensor:
    rows = rows.clone()
    th.embedding_renorm_(rows, th.arange(rows.shape[0]), 1.0, 2.0)
    return rows


def test_known_tasks_keep_their_index_and_the_new_task_gets_the_next(trained):
    env = make_multitask_vec_env([NEW_TASK], n_envs_per_task=2, seed=0, known_tasks=trained.tasks)
    assert [task.name for task in env.tasks] == [*TASKS, NEW_TASK]
    assert env.column_tasks.tolist() == [2, 2] and env.observation_space["observation"].shape == (10,)
    obs = env.reset()
    assert obs["task"].tolist() == [2, 2] and np.all(obs["observation"][:, 4:] == 0)
    assert env.action_masks().tolist() == [[1, 0], [1, 1], [1, 0]]
    with pytest.raises(ValueError, match="must fit"):
        make_multitask_vec_env(["Hopper-v5"], known_tasks=trained.tasks)  # 11 observation entries > 10
    with pytest.raises(ValueError, match="distinct"):
        make_multitask_vec_env(["Pendulum-v1"], known_tasks=trained.tasks)


def test_the_adapted_model_extends_the_embedding_and_copies_everything_else(trained):
    new = adapted_model(trained, NEW_TASK, init_embedding="mean")
    assert [task.name for task in new.tasks] == [*TASKS, NEW_TASK]
    assert new.observation_space["task"].n == 3 and new.action_masks == [[1, 0], [1, 1], [1, 0]]
    # the trained tasks keep their discount; InvertedPendulum (1000 steps, MuJoCo) gets 0.99
    assert new.task_gammas == pytest.approx([*trained.task_gammas, 0.99])
    assert new.episodic == trained.episodic and new.rho == trained.rho and new.num_timesteps == 0
    assert new.replay_buffer.size() == 0
    old, adapted = trained.policy.state_dict(), new.policy.state_dict()
    for key, value in old.items():
        if key not in (EMBEDDING_KEY, "world_model.action_masks"):
            assert th.equal(adapted[key], value), key
    assert th.equal(adapted[EMBEDDING_KEY][:2], old[EMBEDDING_KEY])
    th.testing.assert_close(adapted[EMBEDDING_KEY][2], renormed(old[EMBEDDING_KEY]).mean(dim=0))
    assert new.policy.world_model.q_scale.item() == trained.policy.world_model.q_scale.item()


def test_init_embedding_choices(trained):
    old = trained.policy.state_dict()[EMBEDDING_KEY]
    from_reacher = adapted_model(trained, NEW_TASK, init_embedding="Reacher-v5").policy.state_dict()[EMBEDDING_KEY]
    th.testing.assert_close(from_reacher[2], renormed(old)[1])
    random_row = adapted_model(trained, NEW_TASK, init_embedding="random").policy.state_dict()[EMBEDDING_KEY][2]
    assert not th.allclose(random_row, renormed(old).mean(dim=0))
    with pytest.raises(ValueError, match="name of a trained task"):
        adapted_model(trained, NEW_TASK, init_embedding="Hopper-v5")


def test_embedding_finetuning_changes_only_the_new_row(trained, tmp_path):
    before = {key: value.clone() for key, value in trained.policy.state_dict().items()}
    new = trained.adapt_to_task(NEW_TASK, 80, learning_starts=30)
    assert new._n_updates > 0 and new.trainable == "task_embedding"
    after = new.policy.state_dict()
    changed = {
        key
        for key in before
        if key in after and before[key].shape == after[key].shape and not th.equal(before[key], after[key])
    }
    # only the target Q-ensemble moves (towards the frozen Q-ensemble) besides the new embedding row
    assert changed and all(key.startswith("world_model.target_q.") for key in changed)
    assert th.equal(after[EMBEDDING_KEY][:2], before[EMBEDDING_KEY])
    assert not th.equal(after[EMBEDDING_KEY][2], renormed(before[EMBEDDING_KEY]).mean(dim=0))
    # the trained model itself is untouched
    assert all(th.equal(value, before[key]) for key, value in trained.policy.state_dict().items())
    # the adapted model plans the new task with its action mask and keeps the fine-tuning mode through save/load
    obs = new.env.reset()
    actions, _ = new.predict(obs, deterministic=True)
    assert actions.shape == (1, 2) and actions[0, 1] == 0
    new.save(tmp_path / "adapted.zip")
    loaded = TDMPC2.load(tmp_path / "adapted.zip", env=new.env)
    assert loaded.trainable == "task_embedding" and loaded.tasks == new.tasks
    trainable = [name for name, p in loaded.policy.world_model.named_parameters() if p.requires_grad]
    assert trainable == ["task_embedding.weight"]
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], actions)
    loaded.learn(10, reset_num_timesteps=False)  # continues fine-tuning the embedding only
    continued = loaded.policy.state_dict()
    assert loaded._n_updates > new._n_updates
    assert all(th.equal(continued[key], after[key]) for key in after if "target_q" not in key and key != EMBEDDING_KEY)
    assert not th.equal(continued[EMBEDDING_KEY][2], after[EMBEDDING_KEY][2])


def test_finetune_all_trains_the_networks_but_not_the_trained_rows(trained):
    before = {key: value.clone() for key, value in trained.policy.state_dict().items()}
    new = trained.adapt_to_task(NEW_TASK, 80, finetune="all", learning_starts=30)
    after = new.policy.state_dict()
    assert new.trainable == "all"
    assert not th.equal(after["world_model.policy_prior.0.0.weight"], before["world_model.policy_prior.0.0.weight"])
    assert th.equal(after[EMBEDDING_KEY][:2], before[EMBEDDING_KEY])  # no window of the trained tasks in the buffer


def test_constructor_settings_rebuild_the_same_settings(trained):
    arguments = trained.constructor_settings()
    # every constructor argument but env (a test may read the signature; the package does not)
    assert set(arguments) == set(inspect.signature(TDMPC2.__init__).parameters) - {"self", "env", "_init_setup_model"}
    assert arguments["gamma"] == "auto" and arguments["learning_starts"] == 30 and arguments["policy"] is trained.policy_class
    rebuilt = TDMPC2(env=trained.env, **arguments)
    for name in ("gamma", "task_gammas", "horizon", "num_samples", "batch_size", "episodic", "rho", "precision", "tasks"):
        assert getattr(rebuilt, name) == getattr(trained, name), name


def test_clear_errors(trained):
    single = TDMPC2("MlpPolicy", "Pendulum-v1", seed=0, **small_kwargs())
    with pytest.raises(ValueError, match="needs a multitask model"):
        single.adapt_to_task(NEW_TASK, 10)
    with pytest.raises(ValueError, match="finetune="):
        trained.adapt_to_task(NEW_TASK, 10, finetune="encoder")
    other = make_multitask_vec_env(["Reacher-v5", "Pendulum-v1", NEW_TASK], seed=0)  # the trained tasks in another order
    with pytest.raises(ValueError, match="first tasks are the model's"):
        trained.adapt_to_task(other, 10)
    with pytest.raises(ValueError, match="first tasks are the model's"):
        trained.adapt_to_task(DummyVecEnv([lambda: __import__("gymnasium").make(NEW_TASK)]), 10)
    with pytest.raises(ValueError, match="trainable="):
        trained.set_trainable("encoder")
    with pytest.raises(ValueError, match="needs a multitask model"):
        single.set_trainable("task_embedding")


def test_new_tasks_get_their_episodic_flag_when_the_model_has_a_termination_head(trained):
    # Pendulum and Reacher only end by time limit: no head; InvertedPendulum can end, which the adapted model cannot see
    with pytest.warns(UserWarning, match="no termination head"):
        new = adapted_model(trained, NEW_TASK)
    assert not new.episodic and new.policy.world_model.termination_head is None
    env = make_multitask_vec_env(["Pendulum-v1", NEW_TASK], seed=0)
    episodic = TDMPC2("MultiInputPolicy", env, seed=0, **small_kwargs())
    assert episodic.task_episodic == [False, True]
    adapted = adapted_model(episodic, "MountainCarContinuous-v0")  # can end (reaching the flag)
    assert adapted.task_episodic == [False, True, True] and adapted.planner_config().task_episodic == (False, True, True)
    assert th.equal(
        adapted.policy.state_dict()["world_model.termination_head.2.weight"],
        episodic.policy.state_dict()["world_model.termination_head.2.weight"],
    )

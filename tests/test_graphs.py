"""
compile=True: the plan and the update as whole graphs (sb3_tdmpc.common.graphs). The graph path (the ops the graphs
hold) equals the eager path, reads nothing back to the host in steady state, skips a non-finite update inside the graph;
compiled with fullgraph=True (no graph break) it equals eager, and models save and load across the two.
"""

from collections import Counter

import numpy as np
import pytest
import torch as th
from torch.utils._python_dispatch import TorchDispatchMode

from sb3_tdmpc import TDMPC, TDMPC2
from sb3_tdmpc.envs import make_multitask_vec_env
from sb3_tdmpc.common.graphs import GraphAdam, WholeGraphs, compile_options, graph_optimizer_step
from tests.conftest import SMALL_TDMPC_KWARGS, ImageObsEnv, small_kwargs

# The ops that make a GPU wait for the host (or the host for the GPU).
SYNC_OPS = ("_local_scalar_dense", "nonzero", "is_nonzero", "item")


class SyncCounter(TorchDispatchMode):
    """Counts the ops of :data:`SYNC_OPS` that run while it is active."""

    def __init__(self) -> None:
        super().__init__()
        self.counts: Counter[str] = Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.overloadpacket.__name__
        if name in SYNC_OPS:
            self.counts[name] += 1
        return func(*args, **(kwargs or {}))

    @property
    def total(self) -> int:
        return sum(self.counts.values())


def algorithm_kwargs(algo):
    """Small models; TD-MPC2's Q dropout off (the eager CPU path draws its mask from another random stream)."""
    if algo is TDMPC2:
        kwargs = small_kwargs()
        return {**kwargs, "policy_kwargs": {**kwargs["policy_kwargs"], "dropout": 0.0}}
    return dict(SMALL_TDMPC_KWARGS)


def on_graph_path(model):
    """The model's plan and update on the graph path, uncompiled (the ops of the graphs, one by one)."""
    optimizers = [model.policy.optimizer, model.policy.pi_optimizer]
    model.whole_graphs = WholeGraphs(model.policy.graph_plan, model._graph_update, optimizers, None, model.device)
    model.policy.whole_graphs = model.whole_graphs
    return model


def max_parameter_difference(a, b) -> float:
    first, second = dict(a.policy.named_parameters()), dict(b.policy.named_parameters())
    assert first.keys() == second.keys()
    return max(float((first[name] - second[name]).detach().abs().max()) for name in first)


def fraction_within(a, b, tolerance: float) -> float:
    """The fraction of all parameters of two models that differ by at most ``tolerance``."""
    first, second = dict(a.policy.named_parameters()), dict(b.policy.named_parameters())
    differences = th.cat([(first[name] - second[name]).detach().abs().flatten() for name in first])
    return float((differences <= tolerance).float().mean())


def test_compile_options():
    cpu, cuda = th.device("cpu"), th.device("cuda")
    assert compile_options(False, cpu) is None
    assert compile_options(True, cpu) == {"fullgraph": True, "dynamic": False}
    assert compile_options(True, cuda) == {"fullgraph": True, "dynamic": False, "mode": "reduce-overhead"}
    assert compile_options("max-autotune", cuda) == {"fullgraph": True, "dynamic": False, "mode": "max-autotune"}
    assert compile_options({"backend": "aot_eager"}, cuda) == {"backend": "aot_eager", "fullgraph": True, "dynamic": False}
    with pytest.raises(ValueError, match="compile=3"):
        compile_options(3, cpu)
    with pytest.raises(ValueError, match=r"unknown torch\.compile argument"):
        compile_options({"fullgraf": True}, cpu)


@pytest.mark.parametrize(
    "optimizer_class, kwargs", [(th.optim.Adam, {"fused": True}), (th.optim.AdamW, {"weight_decay": 0.1})]
)
def test_graph_adam_steps_as_torch_and_skips_in_place(optimizer_class, kwargs):
    th.manual_seed(0)
    params = [th.nn.Parameter(th.randn(4, 3)), th.nn.Parameter(th.randn(3))]
    copies = [th.nn.Parameter(p.detach().clone()) for p in params]
    reference = optimizer_class(params, lr=0.01, **kwargs)
    groups = [{"params": copies[:1]}, {"params": copies[1:], "lr": 0.003}]
    graph_optimizer = GraphAdam(optimizer_class(groups, lr=0.01, **kwargs))
    reference.param_groups[0]["params"] = params[:1]
    reference.add_param_group({"params": params[1:], "lr": 0.003})
    graph_optimizer.init_state()
    for _ in range(5):
        grads = [th.randn_like(p) for p in params]
        for p, g in zip(params, grads, strict=True):
            p.grad = g
        reference.step()
        graph_optimizer.step(copies, grads, th.zeros(()))
    for p, q in zip(params, copies, strict=True):
        th.testing.assert_close(q, p, rtol=1e-5, atol=1e-6)
        assert float(graph_optimizer.optimizer.state[q]["step"]) == 5
    before = [q.detach().clone() for q in copies]
    moments = [graph_optimizer.optimizer.state[q]["exp_avg"].clone() for q in copies]
    graph_optimizer.step(copies, [th.full_like(q, float("nan")) for q in copies], th.ones(()))
    for q, old, moment in zip(copies, before, moments, strict=True):
        assert th.equal(q, old) and th.equal(graph_optimizer.optimizer.state[q]["exp_avg"], moment)
        assert float(graph_optimizer.optimizer.state[q]["step"]) == 5


def test_graph_optimizer_step_skips_a_non_finite_loss():
    th.manual_seed(0)
    layer = th.nn.Linear(3, 1)
    graph_optimizer = GraphAdam(th.optim.Adam(layer.parameters(), lr=0.1))
    graph_optimizer.init_state()
    before = [p.detach().clone() for p in layer.parameters()]
    loss = layer(th.full((2, 3), float("nan"))).mean()
    norm, skipped = graph_optimizer_step(graph_optimizer, loss, list(layer.parameters()), 10.0, [loss])
    assert float(skipped) == 1 and not np.isfinite(float(norm))
    assert all(th.equal(p, old) for p, old in zip(layer.parameters(), before, strict=True))
    loss = layer(th.ones(2, 3)).mean()
    _, skipped = graph_optimizer_step(graph_optimizer, loss, list(layer.parameters()), 10.0, [loss])
    assert float(skipped) == 0 and not all(th.equal(p, old) for p, old in zip(layer.parameters(), before, strict=True))


@pytest.mark.parametrize("algo", [TDMPC2, TDMPC])
def test_graph_path_equals_eager(algo):
    kwargs = dict(algorithm_kwargs(algo), seed=0)
    eager = algo("MlpPolicy", "Pendulum-v1", **kwargs).learn(70)
    graph = on_graph_path(algo("MlpPolicy", "Pendulum-v1", **kwargs)).learn(70)
    assert graph._n_updates == eager._n_updates > 50
    assert max_parameter_difference(eager, graph) < 1e-4
    eager_buffers, graph_buffers = dict(eager.policy.named_buffers()), dict(graph.policy.named_buffers())
    assert eager_buffers.keys() == graph_buffers.keys()
    for name, buffer in eager_buffers.items():
        th.testing.assert_close(graph_buffers[name], buffer, rtol=1e-4, atol=1e-5, msg=name)
    obs = np.array([0.3, -0.2, 0.5], dtype=np.float32)
    np.testing.assert_allclose(graph.predict(obs, deterministic=True)[0], eager.predict(obs, deterministic=True)[0], atol=1e-4)


def test_graph_q_scale_update_moves_as_eager_and_holds_on_a_skipped_step():
    # The graph update passes the skip flag as a tensor: 0 moves the scale as the eager update does, 1 holds it.
    world_model = TDMPC2("MlpPolicy", "Pendulum-v1", **small_kwargs()).policy.world_model
    q = th.linspace(0.0, 10.0, 64).view(2, 32, 1)  # a 5-95 percentile range of about 9
    target = float(th.quantile(q.flatten(), 0.95) - th.quantile(q.flatten(), 0.05))
    moved = 1.5 + 0.25 * (target - 1.5)
    for skip, expected in ((None, moved), (th.zeros(()), moved), (th.ones(()), 1.5)):
        world_model.q_scale.fill_(1.5)
        world_model.update_q_scale(q, 0.25, skip)
        assert world_model.q_scale.item() == pytest.approx(expected, rel=1e-6), skip
    world_model.q_scale.fill_(1.5)
    world_model.update_q_scale(q / 100.0, 0.25, th.zeros(()))  # a range below 1 counts as 1
    assert world_model.q_scale.item() == pytest.approx(1.5 + 0.25 * (1.0 - 1.5), rel=1e-6)


@pytest.fixture
def one_torch_thread():
    """
    One torch thread, as every test worker of the suite has: the eager and the graph path then run the same kernels,
    while with several threads their convolutions may split their sums apart, and the round-off can tip the plan's
    draw of an elite among near ties.
    """
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


@pytest.mark.parametrize(
    ("setting", "path"),
    [
        ("multitask", "graphs"),
        pytest.param("multitask", "compiled", marks=pytest.mark.slow),  # its graphs compile for minutes on a CPU
        ("bfloat16", "graphs"),
        ("bfloat16", "compiled"),
        ("pixels", "graphs"),
        ("pixels", "compiled"),
        ("tdmpc-pixels", "graphs"),
        ("tdmpc-pixels", "compiled"),
    ],
)
def test_graph_path_equals_eager_multitask_bfloat16_and_pixels(setting, path, one_torch_thread):
    """
    Updates agree to round-off (bfloat16's rounding reaches 1e-3 in 50 updates); plans of the same weights agree (two
    models whose weights differ by round-off may plan apart: the elites are a discrete choice). ``compiled``: the same
    graphs through ``torch.compile`` (aot_eager, fullgraph).
    """
    algo = TDMPC if setting == "tdmpc-pixels" else TDMPC2
    kwargs = dict(algorithm_kwargs(algo), seed=0)
    if setting == "multitask":

        def env():
            return make_multitask_vec_env(["Pendulum-v1", "MountainCarContinuous-v0"], seed=0)

        policy, tolerance = "MultiInputPolicy", 1e-4
    elif setting in ("pixels", "tdmpc-pixels"):  # the random shift of the update's images, channels-last convolutions

        def env():
            return ImageObsEnv()

        # Adam moves a weight by about the learning rate (3e-4) whatever the size of its gradient: where a ReLU conv
        # layer's gradient is near zero, its round-off moves the weight by up to twice that in either path.
        policy, tolerance = "CnnPolicy", 2e-3
        # every sample an elite: the barely trained model's values are near ties, which round-off breaks either way
        kwargs["num_elites"] = kwargs["num_samples"]
    else:

        def env():
            return "Pendulum-v1"

        policy, tolerance = "MlpPolicy", 1e-2
        kwargs["precision"] = "bfloat16-simulated"  # bfloat16's rounding on any CPU
    eager = algo(policy, env(), **kwargs).learn(70)
    if path == "graphs":
        graph = on_graph_path(algo(policy, env(), **kwargs)).learn(70)
    else:
        graph = algo(policy, env(), compile={"backend": "aot_eager"}, **kwargs).learn(70)
        assert graph.whole_graphs is not None
    assert graph._n_updates == eager._n_updates > 20
    assert max_parameter_difference(eager, graph) < tolerance
    if policy == "CnnPolicy":
        assert fraction_within(eager, graph, 1e-4) > 0.99
    obs = eager.get_env().reset()
    action = eager.predict(obs, deterministic=True)[0]
    if path == "graphs":
        np.testing.assert_allclose(on_graph_path(eager).predict(obs, deterministic=True)[0], action, atol=1e-5)
    else:
        graph.policy.load_state_dict(eager.policy.state_dict())  # the same weights: the same plan
        np.testing.assert_allclose(graph.predict(obs, deterministic=True)[0], action, atol=1e-5)


@pytest.mark.parametrize("algo", [TDMPC2, TDMPC])
def test_graph_path_reads_nothing_back_per_update_or_plan(algo):
    model = on_graph_path(algo("MlpPolicy", "Pendulum-v1", seed=0, **algorithm_kwargs(algo))).learn(60)
    counts = []
    for gradient_steps in (2, 6):
        with SyncCounter() as counter:
            model.train(gradient_steps=gradient_steps, batch_size=model.batch_size)
        counts.append(counter.total)
    assert counts[0] == counts[1] <= 1, counts  # the logger's read of the running Q scale, not one per update
    obs = np.zeros((1, 3), dtype=np.float32)
    with SyncCounter() as counter:
        model.predict(obs)
        model.predict(obs, deterministic=True)
    assert counter.total == 0, counter.counts
    # The eager path checks every update's losses on the host: the counter sees them.
    eager = algo("MlpPolicy", "Pendulum-v1", seed=0, **algorithm_kwargs(algo)).learn(60)
    with SyncCounter() as counter:
        eager.train(gradient_steps=4, batch_size=eager.batch_size)
    assert counter.total >= 4


@pytest.mark.parametrize("algo", [TDMPC2, TDMPC])
def test_graph_path_skips_non_finite_updates_and_raises_after_them(algo):
    """Skipped updates leave every parameter as it was: the targets (TD-MPC: the target model's EMA) and Q scale too."""
    kwargs = small_kwargs() if algo is TDMPC2 else dict(SMALL_TDMPC_KWARGS, target_update_interval=1)  # TDMPC2: dropout
    model = on_graph_path(algo("MlpPolicy", "Pendulum-v1", seed=0, **kwargs)).learn(60)
    model.replay_buffer.rewards[:] = np.nan
    before = {name: p.detach().clone() for name, p in model.policy.named_parameters()}
    if algo is TDMPC:  # the target model's EMA is due at each of these updates
        assert any(name.startswith("target_world_model.") for name in before)
    q_scale = model.policy.world_model.q_scale.clone() if algo is TDMPC2 else None
    buffer = model.replay_buffer
    masses = buffer.sampling_masses.nodes.copy() if algo is TDMPC else None  # TD-MPC's buffer is prioritized
    with pytest.raises(FloatingPointError, match="in 3 of the 3 updates") as error:
        model.train(gradient_steps=3, batch_size=model.batch_size)
    # the message names the non-finite means (the reward loss), not the finite ones (the consistency loss)
    assert "reward_loss=nan" in str(error.value) and "consistency_loss" not in str(error.value)
    assert all(th.equal(p, before[name]) for name, p in model.policy.named_parameters())
    if q_scale is not None:
        assert th.equal(model.policy.world_model.q_scale, q_scale)
    if masses is not None:  # nor are the windows' priorities set from the NaN value errors
        np.testing.assert_array_equal(buffer.sampling_masses.nodes, masses)


@pytest.mark.parametrize("algo", [TDMPC2, TDMPC])
def test_compiled_whole_graphs_equal_eager_and_load_across(algo, tmp_path):
    """
    fullgraph=True (a graph break fails the compile); aot_eager traces the same graphs inductor compiles and draws
    its random numbers from the same stream as eager.
    """
    kwargs = dict(algorithm_kwargs(algo), seed=0)
    eager = algo("MlpPolicy", "Pendulum-v1", **kwargs).learn(60)
    compiled = algo("MlpPolicy", "Pendulum-v1", compile={"backend": "aot_eager"}, **kwargs).learn(60)
    assert compiled._n_updates == eager._n_updates
    assert max_parameter_difference(eager, compiled) < 1e-4
    obs = np.array([0.3, -0.2, 0.5], dtype=np.float32)
    action = eager.predict(obs, deterministic=True)[0]
    np.testing.assert_allclose(compiled.predict(obs, deterministic=True)[0], action, atol=1e-4)
    compiled.save(tmp_path / "compiled.zip")
    as_eager = algo.load(tmp_path / "compiled.zip", compile=False)
    assert as_eager.whole_graphs is None
    np.testing.assert_allclose(as_eager.predict(obs, deterministic=True)[0], action, atol=1e-4)
    eager.save(tmp_path / "eager.zip")
    as_compiled = algo.load(tmp_path / "eager.zip", compile={"backend": "aot_eager"})
    assert as_compiled.whole_graphs is not None
    np.testing.assert_allclose(as_compiled.predict(obs, deterministic=True)[0], action, atol=1e-4)

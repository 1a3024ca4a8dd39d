"""
Whole-graph compilation (``compile=True``): the plan and the update, each one ``torch.compile`` graph with no graph
break (``fullgraph=True``), on CUDA with CUDA graphs (``mode="reduce-overhead"``), as the official TD-MPC2 code runs.

The update's graph holds everything an update does: the losses, the gradients (``torch.autograd.grad``, traced with
dynamo's ``trace_autograd_ops``), the gradient clipping, the optimizer steps (:class:`GraphAdam`, which keeps its state in
the ``torch.optim`` optimizer's own state, so a model saved from either path loads in the other), the target EMA, the Q
scale and the policy-prior step. Nothing in it reads a value back to the host: a non-finite loss or gradient norm turns
its optimizer step into a no-op inside the graph (the parameters and the optimizer state stay as they were) and is
counted in the metrics, which the algorithm reads once per ``train`` call and raises on.
"""

import contextlib
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import torch as th

from sb3_tdmpc.common.layers import graph_ops

# dynamo recompiles a function per planning horizon (TD-MPC's horizon schedule) and per acting mode: room for them all.
RECOMPILE_LIMIT = 64


def compile_options(setting: "bool | str | dict[str, Any]", device: th.device) -> dict[str, Any] | None:
    """
    The ``torch.compile`` options of the whole-graph plan and update.

    :param setting: the algorithm's ``compile``: False (eager), True (defaults), a ``torch.compile`` mode
        ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs") or a dict of ``torch.compile``
        arguments (e.g. ``{"backend": "aot_eager"}``)
    :param device: the model's device; on CUDA the default mode is "reduce-overhead" (CUDA graphs)
    :return: the options (``fullgraph=True`` and ``dynamic=False`` unless given: each shape, horizon and batch size
        gets its own static graph, as CUDA graphs need), or None for eager
    """
    if setting is False or setting is None:
        return None
    if setting is True:
        options: dict[str, Any] = {}
    elif isinstance(setting, str):
        options = {"mode": setting}
    elif isinstance(setting, dict):
        options = dict(setting)
    else:
        raise ValueError(
            f"compile={setting!r}: use False, True, a torch.compile mode such as 'max-autotune', or a dict of "
            "torch.compile arguments."
        )
    unknown = set(options) - {"mode", "backend", "options", "dynamic", "fullgraph"}
    if unknown:
        raise ValueError(f"compile={setting!r}: unknown torch.compile argument(s) {sorted(unknown)}.")
    options.setdefault("fullgraph", True)
    options.setdefault("dynamic", False)
    if th.device(device).type == "cuda" and "mode" not in options and "backend" not in options:
        options["mode"] = "reduce-overhead"
    return options


def uses_cuda_graphs(options: dict[str, Any] | None, device: th.device) -> bool:
    """Whether graphs compiled with ``options`` replay as CUDA graphs on ``device``."""
    if options is None or th.device(device).type != "cuda":
        return False
    mode = options.get("mode")
    return mode in ("reduce-overhead", "max-autotune") or bool(options.get("options", {}).get("triton.cudagraphs"))


@contextlib.contextmanager
def tracing_settings() -> Iterator[None]:
    """dynamo's settings for the whole graphs: autograd traced into the graph, room for the recompilations."""
    import torch._dynamo  # only compiled graphs need dynamo, and importing it takes seconds

    with torch._dynamo.config.patch(trace_autograd_ops=True, recompile_limit=RECOMPILE_LIMIT):
        yield


def clip_gradients(grads: Sequence[th.Tensor], max_norm: float) -> tuple[list[th.Tensor], th.Tensor]:
    """
    ``torch.nn.utils.clip_grad_norm_`` on a list of gradients, without the host: scale all by
    ``min(1, max_norm / (norm + 1e-6))``.

    :return: the clipped gradients and the total 2-norm before clipping
    """
    norm = th.linalg.vector_norm(th.stack([th.linalg.vector_norm(g.float()) for g in grads]))
    scale = (max_norm / (norm + 1e-6)).clamp(max=1.0)
    return [g * scale.to(g.dtype) for g in grads], norm


class GraphAdam:
    """
    The step of a ``torch.optim.Adam``/``AdamW`` as ops that compile into the update's graph: the learning rate of each
    param group comes from a tensor (a schedule changes it without recompiling), and a step is skipped inside the
    graph when ``skip`` is 1 (parameters, moments and step count unchanged). The moments and the step count live in
    the optimizer's ``state`` as its fused step keeps them (step on the parameter's device), so ``state_dict`` and
    ``load_state_dict`` work as for the optimizer itself.

    :param optimizer: the optimizer whose step this is (Adam or AdamW, without ``amsgrad``, ``maximize``)
    """

    def __init__(self, optimizer: th.optim.Optimizer):
        if type(optimizer) not in (th.optim.Adam, th.optim.AdamW):
            raise ValueError(
                f"compile=True steps Adam or AdamW inside the compiled update; got {type(optimizer).__name__}: use "
                "compile=False with this optimizer."
            )
        for group in optimizer.param_groups:
            if group.get("amsgrad") or group.get("maximize") or group.get("differentiable"):
                raise ValueError("compile=True supports Adam/AdamW without amsgrad, maximize and differentiable.")
        self.optimizer = optimizer
        self.decoupled = isinstance(optimizer, th.optim.AdamW)
        device = optimizer.param_groups[0]["params"][0].device
        self.learning_rates = th.zeros(len(optimizer.param_groups), device=device)
        self.sync_learning_rates()

    def sync_learning_rates(self) -> None:
        """Copy the param groups' learning rates (set by the schedule) into the graph's tensor (outside the graph)."""
        rates = [float(group["lr"]) for group in self.optimizer.param_groups]
        self.learning_rates.copy_(th.tensor(rates), non_blocking=True)

    def init_state(self) -> None:
        """Create the moments and step counts the first step would create (outside the graph), on the parameters' device."""
        for group in self.optimizer.param_groups:
            for param in group["params"]:
                state = self.optimizer.state[param]
                if not state:
                    state["step"] = th.zeros((), dtype=th.float32, device=param.device)
                    state["exp_avg"] = th.zeros_like(param, memory_format=th.preserve_format)
                    state["exp_avg_sq"] = th.zeros_like(param, memory_format=th.preserve_format)
                elif state["step"].device != param.device:
                    state["step"] = state["step"].to(param.device, th.float32)

    def step(self, params: Sequence[th.Tensor], grads: Sequence[th.Tensor], skip: th.Tensor) -> None:
        """
        One Adam step of ``params`` (each in one of the optimizer's param groups) with ``grads``.

        :param params: the parameters that have gradients
        :param grads: their (clipped) gradients
        :param skip: 0-dim float, 1 to leave everything as it is
        """
        group_of = {id(p): index for index, group in enumerate(self.optimizer.param_groups) for p in group["params"]}
        keep = 1.0 - skip
        with th.no_grad():
            for param, grad in zip(params, grads, strict=True):
                index = group_of[id(param)]
                group = self.optimizer.param_groups[index]
                beta1, beta2 = group["betas"]
                eps, weight_decay = group["eps"], group["weight_decay"]
                lr = self.learning_rates[index]
                state = self.optimizer.state[param]
                grad = th.where(skip > 0, th.zeros_like(grad), grad)
                if weight_decay != 0 and not self.decoupled:
                    grad = grad + weight_decay * param
                step = state["step"] + keep
                exp_avg = state["exp_avg"].lerp(grad, 1 - beta1)
                exp_avg_sq = state["exp_avg_sq"] * beta2 + (1 - beta2) * grad * grad
                bias_correction1 = 1 - beta1**step
                bias_correction2 = 1 - beta2**step
                denom = exp_avg_sq.sqrt() / bias_correction2.sqrt() + eps
                new_param = param * (1 - lr * weight_decay) if weight_decay != 0 and self.decoupled else param
                new_param = new_param - (lr / bias_correction1) * exp_avg / denom
                state["step"].copy_(step)
                state["exp_avg"].copy_(th.where(skip > 0, state["exp_avg"], exp_avg))
                state["exp_avg_sq"].copy_(th.where(skip > 0, state["exp_avg_sq"], exp_avg_sq))
                param.copy_(th.where(skip > 0, param, new_param))


def not_finite(values: Sequence[th.Tensor]) -> th.Tensor:
    """:return: 0-dim float, 1 where any of ``values`` holds a NaN or an inf"""
    return (~th.isfinite(th.stack([value.detach().float().reshape(()) for value in values]))).any().float()


def graph_optimizer_step(
    graph_optimizer: GraphAdam,
    loss: th.Tensor,
    params: Sequence[th.Tensor],
    max_norm: float,
    checks: Sequence[th.Tensor],
    skip: th.Tensor | None = None,
) -> tuple[th.Tensor, th.Tensor]:
    """
    Gradients of ``loss``, clipping and the optimizer step, in the graph.

    :param graph_optimizer: the step
    :param loss: the loss to minimise
    :param params: the parameters trained by it (those that do not require grad are left out)
    :param max_norm: the largest gradient norm
    :param checks: values that must be finite for the step to happen (the losses)
    :param skip: 0-dim float, 1 to skip the step whatever the checks say (an earlier step of the update was skipped)
    :return: the gradient norm and whether the step was skipped (0-dim float)
    """
    trained = [p for p in params if p.requires_grad]
    grads = th.autograd.grad(loss, trained, allow_unused=True)
    with_grad = [(p, g) for p, g in zip(trained, grads, strict=True) if g is not None]
    clipped, norm = clip_gradients([g for _, g in with_grad], max_norm)
    skipped = not_finite([*checks, norm])
    if skip is not None:
        skipped = th.maximum(skipped, skip)
    graph_optimizer.step([p for p, _ in with_grad], clipped, skipped)
    return norm, skipped


class WholeGraphs:
    """
    The compiled plan and update of one model. Without options (``options=None``) the same functions run uncompiled:
    the ops the graphs hold, one by one.

    :param plan_function: ``(obs, warm_start, min_std, explore) -> packed plan`` (see the policy's ``graph_plan``)
    :param update_function: ``(batch) -> metrics`` on the graph path (see the algorithm's ``_update``)
    :param optimizers: the optimizers the update steps
    :param options: ``torch.compile`` options (:func:`compile_options`), None for uncompiled
    :param device: the model's device
    """

    def __init__(
        self,
        plan_function: Callable[..., th.Tensor],
        update_function: Callable[..., Any],
        optimizers: Sequence[th.optim.Optimizer],
        options: dict[str, Any] | None,
        device: th.device,
    ):
        self.optimizers = {id(optimizer): GraphAdam(optimizer) for optimizer in optimizers}
        self.options = options
        self.cuda_graphs = uses_cuda_graphs(options, device)
        self._plan = plan_function if options is None else th.compile(plan_function, **options)
        self._update = update_function if options is None else th.compile(update_function, **options)

    def optimizer(self, optimizer: th.optim.Optimizer) -> GraphAdam:
        """:return: the graph step of ``optimizer``"""
        return self.optimizers[id(optimizer)]

    def before_updates(self) -> None:
        """Before the updates of a ``train`` call (outside the graphs): learning rates and optimizer state."""
        for graph_optimizer in self.optimizers.values():
            graph_optimizer.init_state()
            graph_optimizer.sync_learning_rates()

    def _run(self, function: Callable[..., th.Tensor], *args: Any) -> th.Tensor:
        if self.cuda_graphs:
            th.compiler.cudagraph_mark_step_begin()
        with tracing_settings() if self.options is not None else graph_ops():
            output = function(*args)
        return output.clone() if self.cuda_graphs else output  # the next replay overwrites a CUDA graph's output

    def plan(self, *args: Any) -> th.Tensor:
        """Run the plan graph. :return: its packed output"""
        return self._run(self._plan, *args)

    def update(self, *args: Any) -> th.Tensor:
        """Run the update graph. :return: its metrics in one tensor"""
        return self._run(self._update, *args)

"""
Mutation testing of the core of the package: the planner, the replay buffers, both algorithms' losses and updates.

A mutant changes one thing in one target function: an arithmetic or comparison operator, a numeric or boolean
constant, ``and``/``or``, a unary minus or ``not``, the test of an ``if`` (negated), or removes a call statement
(``loss.backward()``, ``optimizer.step()``, ...). An unmutated run of the test files records which tests execute
which lines of the target modules (and how long each takes); each mutant then runs the tests that execute its lines,
those that killed the most mutants of its module first, then the fastest, until one fails (killed) or all pass
(survived). A mutant that no test executes is "not covered"; one
that runs past its time limit counts as killed ("timeout"). The mutated module is compiled from the mutated syntax
tree in a forked child of this process (which has torch, SB3 and pytest imported, but not the package), so that
nothing on disk changes and each mutant costs one pytest collection, not one interpreter start.

Prints the score per module and writes every result, with the survivors and the reasons of those judged equivalent
(``EQUIVALENT``), to ``benchmarks/results/mutation.json``:

    python benchmarks/mutation.py
    python benchmarks/mutation.py --modules sb3_tdmpc.common.distributional --test-files tests/test_math.py
    python benchmarks/mutation.py --add-tests tests/test_planner.py --rerun-survivors   # after new tests
    python benchmarks/mutation.py --report-only

Not part of the test suite: a full run takes hours on a 2-core machine (``--workers`` runs mutants side by side).
"""

import argparse
import ast
import copy
import dataclasses
import datetime
import difflib
import importlib.abc
import importlib.util
import json
import linecache
import os
import random
import shlex
import signal
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "mutation.json"
# The coverage of the default results file: a working file, kept out of the results folder.
DEFAULT_COVERAGE = ROOT / "logs" / "mutation" / "coverage.json"

# module -> the functions mutated (qualified names; None: every function of the module)
TARGETS: dict[str, list[str] | None] = {
    "sb3_tdmpc.common.planner": [
        "MPPIConfig.__post_init__",
        "LinearSchedule.__call__",
        "rollout_return",
        "estimate_value",
        "plan",
    ],
    "sb3_tdmpc.tdmpc2.tdmpc2": ["weighted_mse", "TDMPC2.planner_config", "TDMPC2._update", "TDMPC2._update_policy_prior"],
    "sb3_tdmpc.tdmpc.tdmpc": [
        "TDMPC.planner_config",
        "TDMPC.planning_horizon",
        "TDMPC.planning_min_std",
        "TDMPC._update_schedules",
        "TDMPC._update",
        "TDMPC._update_policy",
    ],
    "sb3_tdmpc.common.buffers": [
        "_gather_observation_sequence",
        "_SequenceWindowMixin.add",
        "_SequenceWindowMixin._record_transition",
        "_SequenceWindowMixin.set_last_planner_stats",
        "_SequenceWindowMixin.truncate_last_episodes",
        "_SequenceWindowMixin.can_sample",
        "_SequenceWindowMixin._sample_window_starts",
        "_SequenceWindowMixin.sample",
        "_SequenceWindowMixin._window_rows",
        "_SequenceWindowMixin._stored_rewards_and_terminations",
        "_SequenceWindowMixin._gather_transitions",
        "SequenceReplayBuffer._get_samples",
        "DictSequenceReplayBuffer._get_samples",
        "DictSequenceReplayBuffer._relabel_windows",
    ],
    "sb3_tdmpc.common.prioritized": None,
    "sb3_tdmpc.tdmpc2.world_model": [
        "percentile",
        "WorldModel.with_task",
        "WorldModel.encode",
        "WorldModel.next",
        "WorldModel.reward",
        "WorldModel.predicted_reward",
        "WorldModel.termination",
        "WorldModel.pi",
        "WorldModel.terminal_value",
        "WorldModel.Q",
        "WorldModel.soft_update_target_q",
        "WorldModel.update_q_scale",
    ],
    "sb3_tdmpc.tdmpc.world_model": [
        "frozen",
        "TOLD.encode",
        "TOLD.next",
        "TOLD.reward",
        "TOLD.predicted_reward",
        "TOLD.pi",
        "TOLD.Q",
        "TOLD.terminal_value",
    ],
    "sb3_tdmpc.common.base": ["TDMPCBase.train", "TDMPCBase._gradient_step", "TDMPCBase._optimizer_step"],
    "sb3_tdmpc.common.distributional": None,
}

# The test files whose tests may kill a mutant (tests that start subprocesses would not see it and are left out).
TEST_FILES = [
    "tests/test_math.py",
    "tests/test_planner.py",
    "tests/test_tdmpc.py",
    "tests/test_buffers.py",
    "tests/test_buffer_properties.py",
    "tests/test_prioritized.py",
    "tests/test_her.py",
    "tests/test_image_buffer.py",
    "tests/test_run.py",
    "tests/test_save_load.py",
    "tests/test_predict.py",
    "tests/test_act.py",
    "tests/test_multitask_model.py",
    "tests/test_precision.py",
    "tests/test_graphs.py",
    "tests/test_deterministic.py",
    "tests/test_adaptation.py",
    "tests/test_tdmpc_pixels.py",
]

# Survivors judged equivalent (no observable behaviour differs): (module, source line, original, mutant) -> why.
_TWO_HOT_LOWER = "lower = position.floor().nan_to_num(0.0).clamp(0, num_bins - 1)"
_CHOSEN_ELITE = "action = elite_actions[0].gather(1, chosen[:, :, None].expand(-1, -1, action_dim)).squeeze(1)"
_PRIOR_ROLLOUT_STEP = "if t < horizon - 1:"
_ACCEPTANCE = "acceptance = self.n_valid_windows / n_candidates"
_REJECTION_FIRST = "if batch_size / acceptance < n_candidates:"
_ROUND_SIZE = "n_draw = math.ceil(1.2 * n_missing / acceptance) + 8"
_Q_PAIR = "if action.requires_grad and not z.requires_grad and th.is_grad_enabled():"
_Q_PAIR_TEST = "action.requires_grad and not z.requires_grad and th.is_grad_enabled()"
_SAME_Q = "both forms compute cat([z, a]) @ W with the same gradients: the cost of the backward pass only"
_CANDIDATE_VALID = "valid = self.segment_lengths[(start_rows + horizon - 1) % length, env_indices] >= horizon"
_SAME_DRAW = "a cost of the draw only: rejection and enumeration both draw uniformly among the valid windows"
_TREE_CAPACITY = "self.capacity = 1 << max(0, (capacity - 1).bit_length())"
_MORE_LEAVES = "a larger power of two: the extra leaves stay 0, so no sum, maximum or prefix search changes"
_ANY_NEGATIVE = "NumPy reads any negative size in reshape as the one to infer: reshape(-2) is reshape(-1)"
# (module, stripped source line, original, mutated[, column]) -> why the change cannot alter behaviour.
EQUIVALENT: dict[tuple[str, str, str, str] | tuple[str, str, str, str, int], str] = {
    ("sb3_tdmpc.common.distributional", _TWO_HOT_LOWER, "num_bins - 1", "num_bins + 1"): (
        "the position is already clamped to [0, num_bins - 1], so its floor never exceeds the bound"
    ),
    ("sb3_tdmpc.common.distributional", _TWO_HOT_LOWER, "1", "2"): (
        "a position of num_bins - 1 then puts weight 0 on bin num_bins - 2 and 1 on the last bin: the same target"
    ),
    (
        "sb3_tdmpc.common.planner",
        "action = action + std[0] * randn(n_envs, action_dim)",
        "action + std[0] * randn(n_envs, action_dim)",
        "action - std[0] * randn(n_envs, action_dim)",
    ): ("the exploration noise is a standard normal draw, whose negation has the same distribution"),
    ("sb3_tdmpc.common.planner", _PRIOR_ROLLOUT_STEP, "t < horizon - 1", "t <= horizon - 1"): (
        "one more dynamics step of the policy-prior rollout, whose latent is never read"
    ),
    ("sb3_tdmpc.common.planner", _PRIOR_ROLLOUT_STEP, "horizon - 1", "horizon + 1"): (
        "two more dynamics steps of the policy-prior rollout, whose latents are never read"
    ),
    ("sb3_tdmpc.common.planner", _CHOSEN_ELITE, "-1", "1", 70): (
        "chosen[:, :, None] is (n_envs, 1, 1): expand keeps its size-1 second dimension with -1 or 1"
    ),
    (
        "sb3_tdmpc.common.planner",
        "mean = config.momentum * mean + (1 - config.momentum) * elite_mean if config.momentum > 0 else elite_mean",
        "config.momentum > 0",
        "config.momentum >= 0",
    ): "momentum 0 mixes 0 * mean + 1 * elite_mean: the elite mean itself (the means are finite)",
    (
        "sb3_tdmpc.tdmpc2.tdmpc2",
        "return (weights * (prediction - target).pow(2).mean(dim=-1, keepdim=True)).mean()",
        "-1",
        "1",
    ): "the latents are (B, features): their last dimension is dimension 1",
    (
        "sb3_tdmpc.tdmpc2.tdmpc2",
        "gamma = th.tensor(self.task_gammas, device=self.device)[task].unsqueeze(-1)  # (B, 1)",
        "-1",
        "1",
    ): "the discounts of the windows' tasks are (B,): a new last dimension is dimension 1",
    ("sb3_tdmpc.common.distributional", _TWO_HOT_LOWER, "0.0", "1.0"): (
        "only a NaN target reaches it, whose weights are NaN at any index: the loss is NaN and the update raises either way"
    ),
    # The window draw: rejection rounds of uniform candidates, then uniform enumeration of the valid windows for the
    # windows still missing. Both draw uniformly among the valid windows, so how many candidates a round draws, how
    # many rounds run and which of the two is tried first change the cost, not the distribution of the batch.
    ("sb3_tdmpc.common.buffers", _ACCEPTANCE, "self.n_valid_windows / n_candidates", "self.n_valid_windows * n_candidates"): (
        _SAME_DRAW
    ),
    (
        "sb3_tdmpc.common.buffers",
        _REJECTION_FIRST,
        "batch_size / acceptance < n_candidates",
        "batch_size / acceptance <= n_candidates",
    ): (_SAME_DRAW),
    ("sb3_tdmpc.common.buffers", _REJECTION_FIRST, "batch_size / acceptance", "batch_size * acceptance"): _SAME_DRAW,
    ("sb3_tdmpc.common.buffers", _ROUND_SIZE, "1.2", "2.2"): _SAME_DRAW,
    ("sb3_tdmpc.common.buffers", _ROUND_SIZE, "8", "9"): _SAME_DRAW,
    ("sb3_tdmpc.common.buffers", _ROUND_SIZE, "1.2 * n_missing", "1.2 / n_missing"): _SAME_DRAW,
    ("sb3_tdmpc.common.buffers", _ROUND_SIZE, "1.2 * n_missing / acceptance", "1.2 * n_missing * acceptance"): _SAME_DRAW,
    ("sb3_tdmpc.common.buffers", "if n_missing == 0:", "n_missing == 0", "n_missing != 0"): _SAME_DRAW,
    ("sb3_tdmpc.common.buffers", "if n_missing == 0:", "0", "1"): _SAME_DRAW,
    (
        "sb3_tdmpc.common.buffers",
        _CANDIDATE_VALID,
        "self.segment_lengths[(start_rows + horizon - 1) % length, env_indices] >= horizon",
        "self.segment_lengths[(start_rows + horizon - 1) % length, env_indices] > horizon",
    ): (
        "segment lengths are capped at the horizon: no candidate passes, and the enumeration draws the whole batch, "
        "uniformly as well"
    ),
    ("sb3_tdmpc.common.buffers", "if n_missing > 0:", "n_missing > 0", "n_missing >= 0"): (
        "with nothing missing the enumeration draws 0 windows: the same batch"
    ),
    # TD-MPC2's Q: the pair (z, a) stands for cat([z, a]) with the same values and gradients, its z product kept out of
    # the backward pass when z needs no gradient; which form runs is a cost only.
    (
        "sb3_tdmpc.tdmpc2.world_model",
        _Q_PAIR,
        _Q_PAIR,
        "if not (action.requires_grad and (not z.requires_grad) and th.is_grad_enabled()):",
    ): _SAME_Q,
    ("sb3_tdmpc.tdmpc2.world_model", _Q_PAIR, _Q_PAIR_TEST, _Q_PAIR_TEST.replace(" and ", " or ")): _SAME_Q,
    ("sb3_tdmpc.tdmpc2.world_model", _Q_PAIR, "not z.requires_grad", "z.requires_grad"): _SAME_Q,
    ("sb3_tdmpc.tdmpc.world_model", "if std <= 0:", "std <= 0", "std < 0"): (
        "std 0 adds zero noise; the clamp into (-1 + 1e-6, 1 - 1e-6) changes only a tanh within 1e-6 of +-1"
    ),
    (
        "sb3_tdmpc.tdmpc.world_model",
        "action = mean + noise.clamp(-self.policy_noise_clip, self.policy_noise_clip)",
        "mean + noise.clamp(-self.policy_noise_clip, self.policy_noise_clip)",
        "mean - noise.clamp(-self.policy_noise_clip, self.policy_noise_clip)",
    ): "the noise is a clipped standard normal draw, whose negation has the same distribution",
    (
        "sb3_tdmpc.common.distributional",
        "return symexp(F.softmax(logits, dim=-1) @ bins.unsqueeze(-1))",
        "-1",
        "1",
        61,
    ): "the bins are 1-D: unsqueeze(1) is unsqueeze(-1)",
    ("sb3_tdmpc.tdmpc2.world_model", "action_dims = mask.sum(-1, keepdim=True)", "-1", "1"): (
        "where the log-probabilities are read (the policy update, acting) the task index is (B,), the masks (B, A): "
        "dimension 1 is the last; the planner's (n_envs, 1) tasks read only the action"
    ),
    ("sb3_tdmpc.tdmpc2.world_model", "for target, parameter in zip(targets, online, strict=True):", "True", "False"): (
        "the target heads are a copy of the online heads: the two lists always have the same length"
    ),
    ("sb3_tdmpc.common.base", "optimizer.zero_grad(set_to_none=True)", "True", "False"): (
        "every parameter of each optimizer is reached by its loss at every update: zeroed gradients accumulate the same "
        "values as new ones, and no parameter is left with a zero gradient for Adam to step on"
    ),
    # The segment trees: leaves past the capacity asked for stay 0, nodes past 2 * capacity are never read.
    ("sb3_tdmpc.common.prioritized", _TREE_CAPACITY, "capacity - 1", "capacity + 1"): _MORE_LEAVES,
    ("sb3_tdmpc.common.prioritized", _TREE_CAPACITY, "0", "1"): _MORE_LEAVES,
    ("sb3_tdmpc.common.prioritized", "self.nodes = np.zeros(2 * self.capacity, dtype=np.float64)", "2", "3"): (
        "nodes past 2 * capacity are never read or written"
    ),
    (
        "sb3_tdmpc.common.prioritized",
        "return self.nodes[np.asarray(leaves) + self.capacity]",
        "np.asarray(leaves) + self.capacity",
        "np.asarray(leaves) - self.capacity",
    ): ("the nodes array has 2 * capacity entries: index leaf - capacity (negative) is the entry leaf + capacity"),
    (
        "sb3_tdmpc.common.prioritized",
        "nodes = np.asarray(leaves, dtype=np.int64).reshape(-1) + self.capacity",
        "1",
        "2",
    ): _ANY_NEGATIVE,
    ("sb3_tdmpc.common.prioritized", "indices = np.asarray(indices, dtype=np.int64).reshape(-1)", "1", "2"): _ANY_NEGATIVE,
    (
        "sb3_tdmpc.common.prioritized",
        "priorities = np.asarray(priorities, dtype=np.float64).reshape(-1)",
        "1",
        "2",
    ): _ANY_NEGATIVE,
    (
        "sb3_tdmpc.common.prioritized",
        "probabilities = self.sampling_masses[window_ids] / total_mass",
        "self.sampling_masses[window_ids] / total_mass",
        "self.sampling_masses[window_ids] * total_mass",
    ): ("the importance weights are divided by their largest: a constant factor on every probability cancels"),
}

# (module, stripped source line) -> what the tests of the default budget cannot see of the mutants of that line, for
# survivors that are not equivalent.
_COMPILED_BRANCH = (
    "runs only inside torch.compile, where the line tracer sees nothing, so no test is chosen for it; "
    "tests/test_graphs.py::test_compiled_whole_graphs_equal_eager_and_load_across runs it against eager"
)
NOTES: dict[tuple[str, str], str] = {
    ("sb3_tdmpc.common.base", "elapsed_ms = 1000 * (time.perf_counter() - start)"): (
        "a logged wall-clock time: tests bound it by the call's own duration, which 1001 instead of 1000 stays within"
    ),
    ("sb3_tdmpc.tdmpc2.world_model", "if isinstance(tau, th.Tensor):"): (
        "eagerly the per-tensor lerp_ and the foreach lerp do the same update with a number or a 0-dim tensor; the "
        "tensor form is that of the compiled update, whose test (tests/test_graphs.py::"
        "test_compiled_whole_graphs_equal_eager_and_load_across) is longer than the default limit"
    ),
    (
        "sb3_tdmpc.common.planner",
        "if th.compiler.is_compiling():  # dynamo has no out= into a strided view; the compiler fuses the copy anyway",
    ): (
        "eager, both branches draw the same samples; compiled, dynamo refuses out= into a view: "
        "tests/test_graphs.py::test_compiled_whole_graphs_equal_eager_and_load_across[TDMPC2] kills it, a test longer "
        "than the default limit (--max-test-seconds 2000 runs it)"
    ),
    (
        "sb3_tdmpc.common.planner",
        "draw = th.addcmul(mean.unsqueeze(2), std.unsqueeze(2), noise).clamp(-1, 1)",
    ): _COMPILED_BRANCH,
    (
        "sb3_tdmpc.common.planner",
        "sampled.copy_(draw if sequence_mask is None else draw * sequence_mask)",
    ): _COMPILED_BRANCH,
}

# Calls whose removal only changes what is logged or warned about.
REPORTING_CALLS = {"record", "warn", "info", "debug", "print", "dump"}

BINARY_SWAPS = {
    ast.Add: ast.Sub,
    ast.Sub: ast.Add,
    ast.Mult: ast.Div,
    ast.Div: ast.Mult,
    ast.FloorDiv: ast.Div,
    ast.Mod: ast.FloorDiv,
    ast.Pow: ast.Mult,
    ast.BitAnd: ast.BitOr,
    ast.BitOr: ast.BitAnd,
    ast.LShift: ast.RShift,
    ast.RShift: ast.LShift,
}
COMPARE_SWAPS = {
    ast.Lt: ast.LtE,
    ast.LtE: ast.Lt,
    ast.Gt: ast.GtE,
    ast.GtE: ast.Gt,
    ast.Eq: ast.NotEq,
    ast.NotEq: ast.Eq,
    ast.Is: ast.IsNot,
    ast.IsNot: ast.Is,
    ast.In: ast.NotIn,
    ast.NotIn: ast.In,
}


@dataclasses.dataclass
class Mutant:
    """One change to one target function: ``index`` counts the mutation sites of its module in traversal order."""

    module: str
    function: str
    index: int
    kind: str
    line: int
    column: int
    end_line: int
    original: str
    mutated: str
    context: str  # the source line where the mutant starts
    status: str = "pending"  # killed | survived | timeout | not covered | error
    tests_run: int = 0
    killed_by: str | None = None  # the first test that failed
    seconds: float = 0.0
    cpu_seconds: float = 0.0  # of the child, as its time limit counts them


# ---------------------------------------------------------------------------------------------------------- mutants


def module_path(module: str) -> Path:
    return ROOT / Path(*module.split(".")).with_suffix(".py")


def target_functions(tree: ast.Module, names: list[str] | None) -> list[tuple[str, ast.AST]]:
    """The (qualified name, node) of the functions to mutate, in source order."""
    found: list[tuple[str, ast.AST]] = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.ClassDef):
                visit(child, f"{prefix}{child.name}.")
            elif isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                name = f"{prefix}{child.name}"
                if names is None or name in names:
                    found.append((name, child))

    visit(tree, "")
    missing = set(names or ()) - {name for name, _ in found}
    if missing:
        raise SystemExit(f"mutation: no function {sorted(missing)} in the target module; update TARGETS")
    return found


def _is_reporting_call(call: ast.Call) -> bool:
    func = call.func
    name = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else ""
    return name in REPORTING_CALLS


def _skipped_subtrees(function: ast.AST) -> set[int]:
    """ids of nodes not to mutate: annotations, docstrings, f-strings, raise/assert statements and reporting calls."""
    skipped: set[int] = set()

    def skip(node: ast.AST | None) -> None:
        if node is not None:
            skipped.update(id(inner) for inner in ast.walk(node))

    for node in ast.walk(function):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            skip(node.returns)
            for arg in node.args.args + node.args.kwonlyargs + node.args.posonlyargs:
                skip(arg.annotation)
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                skip(body[0])
            for default in node.args.defaults + [d for d in node.args.kw_defaults if d is not None]:
                skip(default)
        elif isinstance(node, ast.AnnAssign):
            skip(node.annotation)
        elif isinstance(node, (ast.JoinedStr, ast.Raise, ast.Assert)):
            skip(node)
        elif isinstance(node, ast.Call) and _is_reporting_call(node):
            skip(node)
    return skipped


def mutation_sites(function: ast.AST, source: str, lines: list[str]) -> list[tuple[ast.AST, str, str]]:
    """The sites of one function, in traversal order: (node, kind, description of the mutant)."""
    skipped = _skipped_subtrees(function)
    sites: list[tuple[ast.AST, str, str]] = []
    for node in ast.walk(function):
        if id(node) in skipped or "pragma: no mutate" in lines[getattr(node, "lineno", 1) - 1]:
            continue
        if isinstance(node, ast.BinOp) and type(node.op) in BINARY_SWAPS:
            if any(isinstance(side, ast.Constant) and isinstance(side.value, str) for side in (node.left, node.right)):
                continue
            sites.append((node, "operator", f"{type(node.op).__name__} -> {BINARY_SWAPS[type(node.op)].__name__}"))
        elif isinstance(node, ast.AugAssign) and type(node.op) in BINARY_SWAPS:
            sites.append((node, "operator", f"{type(node.op).__name__}= -> {BINARY_SWAPS[type(node.op)].__name__}="))
        elif isinstance(node, ast.Compare):
            for position, op in enumerate(node.ops):
                if type(op) in COMPARE_SWAPS:
                    sites.append((node, f"compare:{position}", f"{type(op).__name__} -> {COMPARE_SWAPS[type(op)].__name__}"))
        elif isinstance(node, ast.Constant) and type(node.value) in (int, float, bool):
            sites.append((node, "constant", "True <-> False" if isinstance(node.value, bool) else "+1"))
        elif isinstance(node, ast.BoolOp):
            sites.append((node, "boolean", "and <-> or"))
        elif isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.Not)):
            sites.append((node, "unary", f"drop {type(node.op).__name__}"))
        elif isinstance(node, ast.If) and not isinstance(node.test, (ast.Compare, ast.UnaryOp)):
            sites.append((node, "negate", "if not"))
        elif isinstance(node, ast.Expr) and isinstance(node.value, ast.Call) and not _is_reporting_call(node.value):
            sites.append((node, "remove call", "statement removed"))
    return sites


def mutate_node(node: ast.AST, kind: str) -> ast.AST:
    """A mutated copy of ``node`` (same location)."""
    new = copy.deepcopy(node)
    if kind == "operator":
        new.op = BINARY_SWAPS[type(node.op)]()  # type: ignore[attr-defined]
    elif kind.startswith("compare:"):
        position = int(kind.split(":")[1])
        new.ops[position] = COMPARE_SWAPS[type(node.ops[position])]()  # type: ignore[attr-defined]
    elif kind == "constant":
        value = node.value  # type: ignore[attr-defined]
        new.value = (not value) if isinstance(value, bool) else value + 1  # type: ignore[attr-defined]
    elif kind == "boolean":
        new.op = ast.Or() if isinstance(node.op, ast.And) else ast.And()  # type: ignore[attr-defined]
    elif kind == "unary":
        new = copy.deepcopy(node.operand)  # type: ignore[attr-defined]
    elif kind == "negate":
        new.test = ast.UnaryOp(op=ast.Not(), operand=new.test)  # type: ignore[attr-defined]
    elif kind == "remove call":
        new = ast.Pass()
    else:
        raise ValueError(kind)
    return ast.copy_location(ast.fix_missing_locations(ast.copy_location(new, node)), node)


def _text(node: ast.AST, source: str) -> str:
    if isinstance(node, ast.If):  # the header only
        return f"if {ast.get_source_segment(source, node.test) or ast.unparse(node.test)}:"
    return " ".join((ast.get_source_segment(source, node) or ast.unparse(node)).split())


def enumerate_mutants(module: str, names: list[str] | None) -> list[Mutant]:
    source = module_path(module).read_text()
    tree = ast.parse(source)
    lines = source.splitlines()
    mutants: list[Mutant] = []
    for function, node in target_functions(tree, names):
        for site, kind, _ in mutation_sites(node, source, lines):
            mutated = mutate_node(site, kind)
            original_text = _text(site, source)
            if isinstance(site, ast.If):
                mutated_text = f"if {ast.unparse(mutated.test)}:"  # type: ignore[attr-defined]
            else:
                mutated_text = ast.unparse(mutated)
            end_line = site.lineno if isinstance(site, ast.If) else site.end_lineno or site.lineno
            context = lines[site.lineno - 1].strip()
            mutants.append(
                Mutant(
                    module,
                    function,
                    len(mutants),
                    kind,
                    site.lineno,
                    site.col_offset,
                    end_line,
                    original_text,
                    mutated_text,
                    context,
                )
            )
    return mutants


def mutated_code(mutant: Mutant, names: list[str] | None) -> Any:
    """The module's code object with the mutant applied (sites are found again in the same order)."""
    path = module_path(mutant.module)
    source = path.read_text()
    tree = ast.parse(source)
    lines = source.splitlines()
    sites = [site for _, node in target_functions(tree, names) for site in mutation_sites(node, source, lines)]
    target, kind, _ = sites[mutant.index]
    replacement = mutate_node(target, kind)

    class Replace(ast.NodeTransformer):
        def generic_visit(self, node: ast.AST) -> ast.AST:
            if node is target:
                return replacement
            return super().generic_visit(node)

    tree = Replace().visit(tree)
    ast.fix_missing_locations(tree)
    return compile(tree, str(path), "exec")


# ------------------------------------------------------------------------------------------------------ processes


class MutantFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Serves one module from a code object instead of its file."""

    def __init__(self, module: str, code: Any, path: str):
        self.module, self.code, self.path = module, code, path

    def find_spec(self, fullname: str, path: Any = None, target: Any = None) -> Any:
        if fullname != self.module:
            return None
        spec = importlib.util.spec_from_loader(fullname, self, origin=self.path)
        spec.has_location = True  # type: ignore[union-attr]
        return spec

    def create_module(self, spec: Any) -> None:
        return None

    def exec_module(self, module: Any) -> None:
        module.__file__ = self.path
        exec(self.code, module.__dict__)


class LineCoverage:
    """pytest plugin: per test, the lines of the target files it executes, its duration and whether it passed."""

    def __init__(self, files: set[str]):
        self.files = files
        self.tests: dict[str, dict[str, Any]] = {}
        self._lines: set[tuple[str, int]] = set()
        self._passed = True

    def _trace(self, frame: Any, event: str, arg: Any) -> Any:
        filename = frame.f_code.co_filename
        if filename not in self.files:
            return None
        self._lines.add((filename, frame.f_lineno))

        def local(frame: Any, event: str, arg: Any) -> Any:
            if event == "line":
                self._lines.add((filename, frame.f_lineno))
            return local

        return local

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(self, item: Any, nextitem: Any) -> Any:
        self._lines, self._passed = set(), True
        start = time.perf_counter()
        sys.settrace(self._trace)
        try:
            yield
        finally:
            sys.settrace(None)
        lines: dict[str, set[int]] = {}
        for filename, line in self._lines:
            lines.setdefault(filename, set()).add(line)
        self.tests[item.nodeid] = {
            "seconds": round(time.perf_counter() - start, 3),
            "passed": self._passed,
            "lines": {name: sorted(values) for name, values in lines.items()},
        }

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_makereport(self, item: Any, call: Any) -> Any:
        outcome = yield
        report = outcome.get_result()
        if report.failed or report.skipped:
            self._passed = False


def machine_and_versions() -> dict[str, Any]:
    """The machine summary and library versions, read in a forked child (this process does not import the package)."""
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:
        code = 1
        try:
            os.close(read_end)
            from sb3_tdmpc.common.hardware import library_versions, machine_summary

            with os.fdopen(write_end, "w") as pipe:
                json.dump({"machine": machine_summary("cpu"), "versions": library_versions()}, pipe)
            code = 0
        finally:
            os._exit(code)
    os.close(write_end)
    with os.fdopen(read_end) as pipe:
        text = pipe.read()
    os.waitpid(pid, 0)
    return json.loads(text)


def _silence() -> None:
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    os.dup2(devnull, 2)


PYTEST_OPTIONS = ["-q", "-p", "no:cacheprovider", "--assert=plain", "-W", "ignore", "-m", "not slow and not cuda"]


def run_coverage(test_files: list[str], files: set[str], output: Path, log: Path) -> None:
    """In a forked child: the unmutated tests with line coverage, written to ``output`` as JSON."""
    pid = os.fork()
    if pid == 0:
        code = 1
        try:
            fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
            os.dup2(fd, 1)
            os.dup2(fd, 2)
            plugin = LineCoverage(files)
            pytest.main([*test_files, *PYTEST_OPTIONS, "-p", "no:randomly"], plugins=[plugin])
            output.write_text(json.dumps(plugin.tests))
            code = 0
        finally:
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    if os.waitstatus_to_exitcode(status) != 0 or not output.exists():
        raise SystemExit(f"mutation: the unmutated coverage run failed; see {log}")


class FirstFailure:
    """pytest plugin of a mutant's child: writes the id of the first test that fails to ``path``."""

    def __init__(self, path: str):
        self.path = path

    def pytest_runtest_logreport(self, report: Any) -> None:
        if report.failed and not os.path.exists(self.path):
            Path(self.path).write_text(report.nodeid)


def start_mutant(mutant: Mutant, names: list[str] | None, tests: list[str], failure_file: str) -> int:
    """Fork a child that runs ``tests`` against the mutant; its exit code is pytest's (0: the mutant survived)."""
    code = mutated_code(mutant, names)
    pid = os.fork()
    if pid == 0:
        rc = 98
        try:
            os.setpgid(0, 0)
            _silence()
            path = str(module_path(mutant.module))
            sys.meta_path.insert(0, MutantFinder(mutant.module, code, path))
            linecache.checkcache(path)
            rc = int(pytest.main([*tests, "-x", *PYTEST_OPTIONS], plugins=[FirstFailure(failure_file)]))
        except BaseException:
            rc = 99
        finally:
            os._exit(rc)
    return pid


def cpu_seconds(pid: int) -> float:
    """User and system CPU time of a running process and of its waited-for children (0 once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return sum(int(value) for value in fields[11:15]) / os.sysconf("SC_CLK_TCK")


def warm_up() -> None:
    """The first calls of torch's CPU kernels and of an environment, once here instead of in every child."""
    import gymnasium as gym
    import torch as th

    layer = th.nn.Linear(8, 8)
    optimizer = th.optim.Adam(layer.parameters())
    layer(th.randn(4, 8)).square().mean().backward()
    optimizer.step()
    gym.make("Pendulum-v1").reset(seed=0)


def sources_path(coverage_path: Path) -> Path:
    """:return: the file beside a coverage file that holds the target sources its line numbers refer to"""
    return coverage_path.with_name(coverage_path.stem + "_sources.json")


def current_sources() -> dict[str, str]:
    """:return: the text of each target module, by the path the coverage records name it by"""
    return {str(module_path(module)): module_path(module).read_text() for module in TARGETS}


def line_mapping(old: str, new: str) -> dict[int, int]:
    """:return: old line number -> new line number of the lines ``new`` keeps unchanged from ``old`` (1-based)"""
    matcher = difflib.SequenceMatcher(None, old.splitlines(), new.splitlines(), autojunk=False)
    return {a + 1 + k: b + 1 + k for a, b, size in matcher.get_matching_blocks() for k in range(size)}


def remapped_coverage(coverage: dict[str, Any], recorded: dict[str, str], current: dict[str, str]) -> dict[str, Any]:
    """
    :param recorded: the sources the coverage was traced on
    :param current: the sources now
    :return: the coverage with the line numbers of the unchanged lines of changed files moved to where they are now;
        changed and new lines keep no record (a test traced again with ``--add-tests`` records them)
    """
    mappings = {path: line_mapping(recorded[path], text) for path, text in current.items() if recorded.get(path) != text}
    remapped = {}
    for nodeid, record in coverage.items():
        lines = dict(record["lines"])
        for path, mapping in mappings.items():
            if path in lines:
                lines[path] = sorted(mapping[line] for line in lines[path] if line in mapping)
        remapped[nodeid] = {**record, "lines": lines}
    return remapped


def follow_source_changes(coverage_path: Path) -> None:
    """
    Keep a coverage file's line numbers on the current target sources: where a target changed since it was traced,
    move the records of its unchanged lines and say which files changed. A coverage file without its sources is taken
    to be of the current ones.
    """
    recorded_path, current = sources_path(coverage_path), current_sources()
    if not recorded_path.exists():
        print(f"{coverage_path.name} has no record of the sources it was traced on: taken to be the current ones")
        recorded_path.write_text(json.dumps(current))
        return
    recorded = json.loads(recorded_path.read_text())
    changed = sorted(Path(path).name for path, text in current.items() if recorded.get(path) != text)
    if changed:
        coverage = remapped_coverage(json.loads(coverage_path.read_text()), recorded, current)
        coverage_path.write_text(json.dumps(coverage))
        recorded_path.write_text(json.dumps(current))
        print(
            f"coverage moved to the current lines of {', '.join(changed)}; their changed lines are covered only by "
            "tests traced again (--add-tests)",
            flush=True,
        )


# ------------------------------------------------------------------------------------------------------ scheduling


def covering_tests(
    mutant: Mutant,
    coverage: dict[str, dict[str, Any]],
    max_seconds: float,
    budget: float,
    kills: dict[str, int],
    first: frozenset[str] = frozenset(),
) -> list[tuple[str, float]]:
    """
    The passing tests that execute a line of the mutant: those in ``first`` (written since its last run), then those
    that killed the most mutants of its module, then the fastest, as many as fit in ``budget`` seconds (their unmutated
    durations; at least one).
    """
    path = str(module_path(mutant.module))
    wanted = set(range(mutant.line, mutant.end_line + 1))
    found = []
    for nodeid, record in coverage.items():
        if record["passed"] and record["seconds"] <= max_seconds and wanted & set(record["lines"].get(path, ())):
            found.append((nodeid, record["seconds"]))
    chosen: list[tuple[str, float]] = []
    for nodeid, seconds in sorted(found, key=lambda pair: (pair[0] not in first, -kills.get(pair[0], 0), pair[1])):
        if chosen and sum(spent for _, spent in chosen) + seconds > budget:
            continue
        chosen.append((nodeid, seconds))
    return chosen


# pytest's exit codes that say nothing of the mutant: an internal error, a test id or file that does not exist (a
# coverage file older than the tests), no test collected; and the child's own failure (99).
HARNESS_ERRORS = {
    int(code) for code in (pytest.ExitCode.INTERNAL_ERROR, pytest.ExitCode.USAGE_ERROR, pytest.ExitCode.NO_TESTS_COLLECTED)
}
HARNESS_ERRORS.add(99)


def outcome(code: int) -> str:
    """
    :param code: the exit code of a mutant's child (pytest's)
    :return: "survived" (its tests passed), "error" (the run says nothing of the mutant; it runs again next time) or
        "killed" (a test failed, the collection failed on the mutated module, or the child crashed)
    """
    if code == 0:
        return "survived"
    return "error" if code in HARNESS_ERRORS else "killed"


def selected_by(nodeid: str, tests: list[str]) -> bool:
    """:return: whether the test ``nodeid`` is one of ``tests`` (files, test ids, ids of parametrized tests)"""
    return any(nodeid == test or nodeid.startswith((f"{test}::", f"{test}[")) for test in tests)


def merged_coverage(coverage: dict[str, Any], added: dict[str, Any], added_tests: list[str]) -> dict[str, Any]:
    """
    :param added_tests: the ids and files whose tests ``added`` holds, traced again
    :return: ``coverage`` without its records of those tests (ids of parametrizations that no longer exist included),
        with ``added``'s
    """
    return {**{nodeid: record for nodeid, record in coverage.items() if not selected_by(nodeid, added_tests)}, **added}


def untraced_tests(coverage: dict[str, Any], tests: list[str]) -> list[str]:
    """:return: the files and ids of ``tests`` of which the coverage holds no record"""
    return [test for test in tests if not any(selected_by(nodeid, [test]) for nodeid in coverage)]


def run_mutants(
    mutants: list[Mutant], coverage: dict[str, Any], args: argparse.Namespace, save: Any, first: frozenset[str] = frozenset()
) -> None:
    """
    Run the pending mutants, ``args.workers`` at a time, each with the covering tests in ``first`` chosen before the
    others; ``save`` is called after each result. A mutant's time limit is
    in CPU seconds of its child (so that other work on the machine does not turn slow tests into timeouts), with a
    wall-clock limit ten times as long for a child that waits instead of computing.
    """
    kills: dict[str, dict[str, int]] = {}
    for mutant in mutants:
        if mutant.killed_by:
            kills.setdefault(mutant.module, {}).setdefault(mutant.killed_by, 0)
            kills[mutant.module][mutant.killed_by] += 1
    running: dict[int, tuple[Mutant, float, float, str]] = {}
    queue = [mutant for mutant in mutants if mutant.status == "pending"]
    with tempfile.TemporaryDirectory() as scratch:
        while queue or running:
            while queue and len(running) < args.workers:
                mutant = queue.pop(0)
                module_kills = kills.get(mutant.module, {})
                tests = covering_tests(mutant, coverage, args.max_test_seconds, args.budget, module_kills, first)
                if not tests:
                    mutant.status = "not covered"
                    save()
                    continue
                mutant.tests_run = len(tests)
                limit = args.timeout_factor * sum(seconds for _, seconds in tests) + args.timeout_extra
                failure_file = os.path.join(scratch, f"{mutant.module}.{mutant.index}")
                pid = start_mutant(mutant, TARGETS[mutant.module], [nodeid for nodeid, _ in tests], failure_file)
                running[pid] = (mutant, time.perf_counter(), limit, failure_file)
            time.sleep(0.5)
            for pid, (mutant, started, limit, failure_file) in list(running.items()):
                spent = cpu_seconds(pid)
                done, status = os.waitpid(pid, os.WNOHANG)
                elapsed = time.perf_counter() - started
                if done == 0 and spent < limit and elapsed < 10 * limit:
                    continue
                if done == 0:
                    os.killpg(pid, signal.SIGKILL)
                    os.waitpid(pid, 0)
                    mutant.status = "timeout"
                else:
                    mutant.status = outcome(os.waitstatus_to_exitcode(status))
                if os.path.exists(failure_file):
                    mutant.killed_by = Path(failure_file).read_text()
                    counts = kills.setdefault(mutant.module, {})
                    counts[mutant.killed_by] = counts.get(mutant.killed_by, 0) + 1
                mutant.seconds = round(elapsed, 2)
                mutant.cpu_seconds = round(spent, 2)
                del running[pid]
                where = f"{mutant.module}:{mutant.line}:{mutant.column}"
                print(f"{mutant.status:>11}  {where}  {mutant.original}  ->  {mutant.mutated}", flush=True)
                save()


# ------------------------------------------------------------------------------------------------------- reporting


def summary(mutants: list[Mutant]) -> list[dict[str, Any]]:
    rows = []
    for module in dict.fromkeys(mutant.module for mutant in mutants):
        mine = [mutant for mutant in mutants if mutant.module == module]
        count = {
            status: sum(m.status == status for m in mine)
            for status in ("killed", "timeout", "survived", "not covered", "error", "pending")
        }
        equivalent = sum(m.status in ("survived", "not covered") and equivalence(m) is not None for m in mine)
        judged = len(mine) - count["pending"] - count["error"]
        detected = count["killed"] + count["timeout"]
        rows.append(
            {
                "module": module,
                "mutants": len(mine),
                **{status.replace(" ", "_"): value for status, value in count.items()},
                "equivalent": equivalent,
                "score": detected / judged if judged else None,
                "score_without_equivalent": detected / (judged - equivalent) if judged - equivalent else None,
            }
        )
    return rows


def equivalence(mutant: Mutant) -> str | None:
    """:return: why the mutant is equivalent (keyed with its column where a line has two alike changes), or None"""
    key = (mutant.module, mutant.context, mutant.original, mutant.mutated)
    return EQUIVALENT.get((*key, mutant.column), EQUIVALENT.get(key))


def note(mutant: Mutant) -> str | None:
    """:return: what the tests of the default budget cannot see of a mutant that is not killed, or None"""
    if mutant.status not in ("survived", "not covered") or equivalence(mutant) is not None:
        return None
    return NOTES.get((mutant.module, mutant.context))


def markdown(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| module | mutants | killed | timeout | survived | not covered | equivalent | score | without equivalent |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in rows:
        score = "-" if row["score"] is None else f"{row['score']:.1%}"
        clean = "-" if row["score_without_equivalent"] is None else f"{row['score_without_equivalent']:.1%}"
        lines.append(
            f"| {row['module']} | {row['mutants']} | {row['killed']} | {row['timeout']} | {row['survived']} | "
            f"{row['not_covered']} | {row['equivalent']} | {score} | {clean} |"
        )
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--modules", nargs="+", default=list(TARGETS), choices=list(TARGETS), help="modules to mutate")
    parser.add_argument("--max-mutants", type=int, default=None, help="a random sample of this many mutants per module")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sample")
    parser.add_argument("--only-lines", default=None, help="only mutants starting on these lines (FIRST-LAST,LINE,...)")
    parser.add_argument("--workers", type=int, default=1, help="mutants run side by side")
    parser.add_argument("--max-test-seconds", type=float, default=60.0, help="tests longer than this (unmutated) are not run")
    parser.add_argument("--budget", type=float, default=60.0, help="a mutant's tests: the fastest that fit in these seconds")
    parser.add_argument(
        "--timeout-factor", type=float, default=4.0, help="a mutant's CPU-time limit: this times its tests' duration"
    )
    parser.add_argument("--timeout-extra", type=float, default=90.0, help="... plus these seconds (import and collection)")
    parser.add_argument("--test-files", nargs="+", default=TEST_FILES, help="the test files whose tests may kill mutants")
    parser.add_argument(
        "--coverage",
        type=Path,
        default=None,
        help="the coverage file, traced on --test-files if it does not exist (default: logs/mutation/coverage.json for "
        "the default --output, else <output>_coverage.json beside it; traced again where it holds none of a test file)",
    )
    parser.add_argument(
        "--output", type=Path, default=RESULTS, help="results file (JSON); a run continues its pending mutants"
    )
    parser.add_argument(
        "--add-tests",
        nargs="+",
        default=[],
        help="tests (ids or files) written since the coverage file: traced, then run first against the mutants they cover",
    )
    parser.add_argument("--rerun-survivors", action="store_true", help="run the survived and not covered mutants again")
    parser.add_argument("--fresh", action="store_true", help="ignore the results of an earlier run in --output")
    parser.add_argument(
        "--report-only", action="store_true", help="update the equivalent mutants of --output, print its table"
    )
    return parser.parse_args(argv)


def earlier_commands(path: Path, fresh: bool) -> list[str]:
    """The commands of the runs that wrote the results file before this one (none with ``--fresh``)."""
    if fresh or not path.exists():
        return []
    data = json.loads(path.read_text())
    return [*data.get("earlier_commands", []), data["command"]]


def mutant_key(mutant: Mutant) -> tuple[str, str, str, str, int]:
    """:return: what identifies a mutant across runs: its module, function, change and index in the module"""
    return (mutant.module, mutant.function, mutant.original, mutant.mutated, mutant.index)


def load_previous(path: Path) -> dict[tuple[str, str, str, str, int], Mutant]:
    if not path.exists():
        return {}
    data = json.loads(path.read_text())
    previous = {}
    for record in data.get("mutants", []):
        if any(field.name not in record for field in dataclasses.fields(Mutant)):
            continue  # written by another version of this script: run again
        mutant = Mutant(**{field.name: record[field.name] for field in dataclasses.fields(Mutant)})
        previous[mutant_key(mutant)] = mutant
    return previous


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    os.chdir(ROOT)
    if args.report_only:
        # the judgements of EQUIVALENT as they stand now, written into the file, and its table
        data = json.loads(args.output.read_text())
        mutants = [
            Mutant(**{field.name: record[field.name] for field in dataclasses.fields(Mutant)}) for record in data["mutants"]
        ]
        data["summary"] = summary(mutants)
        for record, mutant in zip(data["mutants"], mutants, strict=True):
            record["equivalent"], record["note"] = equivalence(mutant), note(mutant)
        args.output.write_text(json.dumps(data, indent=1))
        print(markdown(data["summary"]))
        return 0
    for heavy in ("torch", "numpy", "gymnasium", "stable_baselines3", "hypothesis", "mujoco"):
        __import__(heavy)  # once here, not in every mutant's child
    warm_up()
    assert not any(name.startswith("sb3_tdmpc") for name in sys.modules), "the package must be imported by the children only"

    previous = {} if args.fresh else load_previous(args.output)
    mutants: list[Mutant] = []
    left_out: list[Mutant] = []  # the results of the mutants --only-lines or --max-mutants leave out this time stay
    for module in args.modules:
        found = enumerate_mutants(module, TARGETS[module])
        every = found
        if args.only_lines:
            ranges = [[int(value) for value in part.split("-")] for part in args.only_lines.split(",")]
            found = [mutant for mutant in found if any(span[0] <= mutant.line <= span[-1] for span in ranges)]
        if args.max_mutants is not None and len(found) > args.max_mutants:
            found = sorted(random.Random(args.seed).sample(found, args.max_mutants), key=lambda mutant: mutant.index)
        chosen_keys = {mutant_key(mutant) for mutant in found}
        left_out += [
            previous[mutant_key(mutant)]
            for mutant in every
            if mutant_key(mutant) not in chosen_keys and mutant_key(mutant) in previous
        ]
        for mutant in found:
            done = previous.get(mutant_key(mutant))
            rerun = ("pending", "error", "survived", "not covered") if args.rerun_survivors else ("pending", "error")
            mutants.append(done if done is not None and done.status not in rerun else mutant)
    to_run = [mutant for mutant in mutants if mutant.status == "pending"]
    print(f"{len(mutants)} mutants in {len(args.modules)} modules ({len(to_run)} to run)")
    # the modules of this run that keep results of earlier runs (mutants not run again, lines left out)
    args.kept_modules = {mutant.module for mutant in [*mutants, *left_out] if mutant.status != "pending"}
    kept = [mutant for mutant in previous.values() if mutant.module not in args.modules]  # other modules' results stay
    kept += left_out
    mutants = sorted(mutants + kept, key=lambda mutant: (list(TARGETS).index(mutant.module), mutant.index))

    coverage_path = args.coverage or (
        DEFAULT_COVERAGE if args.output.resolve() == RESULTS else args.output.with_name(args.output.stem + "_coverage.json")
    )
    coverage_path.parent.mkdir(parents=True, exist_ok=True)
    files = {str(module_path(module)) for module in TARGETS}
    first: frozenset[str] = frozenset()
    with tempfile.TemporaryDirectory() as scratch:
        untraced = untraced_tests(json.loads(coverage_path.read_text()), args.test_files) if coverage_path.exists() else []
        if untraced and args.coverage is not None:
            raise SystemExit(
                f"mutation: {coverage_path} holds no test of {' '.join(untraced)}: give the --coverage file traced on "
                "these --test-files, or none (they are traced)"
            )
        if untraced:
            print(f"{coverage_path.name} was traced on other tests (none of {' '.join(untraced)}): traced again")
        if not coverage_path.exists() or untraced:
            print(f"coverage of the unmutated tests ({len(args.test_files)} files)...", flush=True)
            start = time.perf_counter()
            run_coverage(args.test_files, files, coverage_path, Path(scratch) / "coverage.log")
            print(f"  {time.perf_counter() - start:.0f} s", flush=True)
            sources_path(coverage_path).write_text(json.dumps(current_sources()))
        follow_source_changes(coverage_path)
        if args.add_tests:
            print(f"coverage of {len(args.add_tests)} added tests...", flush=True)
            added = Path(scratch) / "added.json"
            run_coverage(args.add_tests, files, added, Path(scratch) / "added.log")
            added_records = json.loads(added.read_text())
            first = frozenset(added_records)  # the tests written for the mutants run first against them
            merged = merged_coverage(json.loads(coverage_path.read_text()), added_records, args.add_tests)
            coverage_path.write_text(json.dumps(merged))
    # only the tests asked for may kill a mutant, whatever else the coverage file holds
    coverage = {
        nodeid: record
        for nodeid, record in json.loads(coverage_path.read_text()).items()
        if selected_by(nodeid, [*args.test_files, *(args.add_tests or [])])
    }

    command = shlex.join(["python", "benchmarks/mutation.py", *sys.argv[1:]])
    earlier = [line for line in earlier_commands(args.output, args.fresh) if line != command]
    header = {"command": command, "earlier_commands": earlier, "date": datetime.date.today().isoformat()}
    header |= machine_and_versions()

    def save() -> None:
        write_results(args, mutants, coverage_path, header)

    # the kept ones are the other modules' results and those left out by --only-lines / --max-mutants: not run
    kept_ids = {id(mutant) for mutant in kept}
    chosen = [mutant for mutant in mutants if id(mutant) not in kept_ids]
    run_mutants(chosen, coverage, args, save, first)
    save()
    print(markdown(summary(mutants)))
    return 0


def test_files_by_module(args: argparse.Namespace) -> dict[str, list[str]]:
    """
    :return: per module the test files its mutants were run against: ``--test-files`` for the modules of this run
        (added to the earlier ones of a module that keeps results of earlier runs), what the results file says for the
        others (its ``test_files`` where it names none per module)
    """
    earlier: dict[str, list[str]] = {}
    if not args.fresh and args.output.exists():
        data = json.loads(args.output.read_text())
        earlier = {module: data.get("test_files", TEST_FILES) for module in TARGETS}
        earlier |= data.get("test_files_by_module", {})
    kept = getattr(args, "kept_modules", set())

    def files(module: str) -> list[str]:
        if module not in args.modules:
            return earlier.get(module, args.test_files)
        if module in kept:
            return list(dict.fromkeys([*earlier.get(module, []), *args.test_files]))
        return args.test_files

    return {module: files(module) for module in TARGETS}


def write_results(args: argparse.Namespace, mutants: list[Mutant], coverage_path: Path, header: dict[str, Any]) -> None:
    coverage = coverage_path.resolve()
    data = {
        **header,
        "settings": {"budget_s": args.budget, "max_test_s": args.max_test_seconds, "workers": args.workers},
        "coverage_file": str(coverage.relative_to(ROOT)) if coverage.is_relative_to(ROOT) else coverage.name,
        "test_files": args.test_files,
        "test_files_by_module": test_files_by_module(args),
        "summary": summary(mutants),
        "mutants": [
            {**dataclasses.asdict(mutant), "equivalent": equivalence(mutant), "note": note(mutant)} for mutant in mutants
        ],
    }
    temporary = args.output.with_suffix(".json.tmp")
    temporary.write_text(json.dumps(data, indent=1))
    temporary.replace(args.output)


if __name__ == "__main__":
    sys.exit(main())

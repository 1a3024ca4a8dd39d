"""
``python -m sb3_tdmpc.enjoy``: RL Baselines3 Zoo's ``enjoy`` with this package's algorithms and env ids registered.

Every zoo flag works as in ``python -m rl_zoo3.enjoy``; the defaults differ: ``--algo tdmpc2`` and ``-f logs``
(the folder ``sb3_tdmpc.train`` writes to). TDMPC2 plans with MPPI at every step; ``enjoy`` passes the planner's
warm start through ``predict``'s ``state`` like an LSTM state.

One flag is added to the zoo's: ``-params key:value ...`` (``--hyperparams``, values are Python literals) changes
attributes of the loaded model, passed to its ``load``: ``-params mpc:False`` evaluates TDMPC2's
policy prior without planning, ``-params planner:"'cem'"`` plans with CEM.

Example (``MUJOCO_GL=egl`` on a headless machine)::

    python -m sb3_tdmpc.enjoy --algo tdmpc2 --env dmc/walker-walk-v0 --no-render -n 1000
    python -m sb3_tdmpc.enjoy --algo tdmpc2 --env dmc/walker-walk-v0 --no-render -n 1000 -params mpc:False
"""

import argparse
import ast
import sys
from typing import Any

from rl_zoo3.enjoy import enjoy
from rl_zoo3.utils import ALGOS
from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_tdmpc.envs import MULTITASK_GROUPS
from sb3_tdmpc.zoo import zoo_argv, zoo_extension


def split_load_overrides(argv: list[str]) -> tuple[list[str], dict[str, Any]]:
    """
    Take ``-params key:value ...`` out of an enjoy command line (the zoo's ``enjoy`` has no such flag). The values are
    Python literals (``mpc:False``, ``planner:'cem'``, ``iterations:8``), read with ``ast.literal_eval``: nothing on
    the command line is run as code.

    :param argv: command line arguments without the program name
    :return: the other arguments, in their order, and the attributes to set on the loaded model
    """
    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    parser.add_argument("-params", "--hyperparams", nargs="+", default=[])
    known, others = parser.parse_known_args(argv)
    overrides = {}
    for pair in known.hyperparams:
        key, separator, value = pair.partition(":")
        if not separator or not key:
            raise ValueError(f"enjoy -params {pair!r}: write key:value, e.g. mpc:False or planner:'cem'.")
        try:
            overrides[key] = literal_value(value)
        except (ValueError, SyntaxError) as error:
            raise ValueError(
                f"enjoy -params {pair!r}: the value must be a Python literal (a number, True/False, None, a quoted "
                f"string such as planner:\"'cem'\", a list or dict of those, or dict(key=literal, ...))."
            ) from error
    return others, overrides


def literal_value(text: str) -> Any:
    """
    :param text: a Python literal, or ``dict(key=literal, ...)`` (the form the zoo's yml files use for dicts)
    :return: its value, computed without running any code
    """
    node = ast.parse(text.strip(), mode="eval").body
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "dict" and not node.args:
        if any(keyword.arg is None for keyword in node.keywords):
            raise ValueError(f"{text!r}: dict(**...) is not a literal")
        return {keyword.arg: ast.literal_eval(keyword.value) for keyword in node.keywords}
    return ast.literal_eval(node)


def with_load_overrides(algorithm: type[BaseAlgorithm], overrides: dict[str, Any]) -> type[BaseAlgorithm]:
    """
    :param algorithm: an SB3 algorithm class
    :param overrides: keyword arguments for its ``load`` (attributes of the loaded model)
    :return: a subclass of ``algorithm`` whose ``load`` passes ``overrides`` (over the caller's keyword arguments) to
        ``algorithm.load``, for the zoo's ``enjoy`` that calls ``ALGOS[algo].load``
    """

    def load(*args: Any, **kwargs: Any) -> BaseAlgorithm:
        return algorithm.load(*args, **{**kwargs, **overrides})

    return type(algorithm.__name__, (algorithm,), {"load": staticmethod(load)})


def main(argv: list[str] | None = None) -> None:
    """
    :param argv: command line arguments without the program name (default: ``sys.argv[1:]``)
    """
    arguments = zoo_argv(sys.argv[1:] if argv is None else argv, conf=False, folder="logs")
    arguments, load_overrides = split_load_overrides(arguments)
    if load_overrides:
        algo_parser = argparse.ArgumentParser(add_help=False)
        algo_parser.add_argument("--algo")
        algo = algo_parser.parse_known_args(arguments)[0].algo
        print(f"Loading the {algo} model with {load_overrides}")
        ALGOS[algo] = with_load_overrides(ALGOS[algo], load_overrides)
    sys.argv = [sys.argv[0], *with_multitask_columns(arguments)]
    with zoo_extension():
        enjoy()


def with_multitask_columns(arguments: list[str]) -> list[str]:
    """
    :param arguments: an enjoy command line
    :return: the same, with ``--n-envs <number of tasks>`` for an ``mt/`` task group given no ``--n-envs`` (a group
        runs at least one column per task; the zoo's enjoy treats a single env differently)
    """
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--env")
    parser.add_argument("--n-envs", type=int)
    known = parser.parse_known_args(arguments)[0]
    tasks = MULTITASK_GROUPS.get(known.env or "")
    if tasks is None or known.n_envs is not None:
        return arguments
    return [*arguments, "--n-envs", str(len(tasks))]


if __name__ == "__main__":
    main()

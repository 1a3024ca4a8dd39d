"""
``python -m sb3_tdmpc.enjoy``: RL Baselines3 Zoo's ``enjoy`` with this package's algorithms and env ids registered.

Every zoo flag works as in ``python -m rl_zoo3.enjoy``; the defaults differ: ``--algo tdmpc2`` and ``-f logs``
(the folder ``sb3_tdmpc.train`` writes to). TDMPC2 plans with MPPI at every step; ``enjoy`` passes the planner's
warm start through ``predict``'s ``state`` like an LSTM state.

Example (``MUJOCO_GL=egl`` on a headless machine)::

    python -m sb3_tdmpc.enjoy --algo tdmpc2 --env dmc/walker-walk-v0 --no-render -n 1000
"""

import sys

from rl_zoo3.enjoy import enjoy

from sb3_tdmpc.zoo import zoo_argv


def main(argv: list[str] | None = None) -> None:
    """
    :param argv: command line arguments without the program name (default: ``sys.argv[1:]``)
    """
    arguments = zoo_argv(sys.argv[1:] if argv is None else argv, conf=False, folder="logs")
    sys.argv = [sys.argv[0], *arguments]
    enjoy()


if __name__ == "__main__":
    main()

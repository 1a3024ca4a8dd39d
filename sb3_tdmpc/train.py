"""
``python -m sb3_tdmpc.train``: RL Baselines3 Zoo's ``train`` with this package's algorithms and env ids registered.

Every zoo flag works as in ``python -m rl_zoo3.train``; the differences are the defaults ``--algo tdmpc2`` and
``-conf sb3_tdmpc/zoo_hyperparams/<algo>.yml`` (when the package ships one for the algorithm; pass ``-conf``
to use another file). Runs are written where the zoo writes them: ``<log-folder>/<algo>/<env>_<run id>/``.

Example::

    python -m sb3_tdmpc.train --algo tdmpc2 --env dmc/walker-walk-v0 --eval-freq 10000 -tb runs
"""

import sys

from rl_zoo3.train import train

from sb3_tdmpc.zoo import zoo_argv


def main(argv: list[str] | None = None) -> None:
    """
    :param argv: command line arguments without the program name (default: ``sys.argv[1:]``)
    """
    arguments = zoo_argv(sys.argv[1:] if argv is None else argv)
    sys.argv = [sys.argv[0], *arguments]
    train()


if __name__ == "__main__":
    main()

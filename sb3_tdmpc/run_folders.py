"""Reading the run folders the zoo writes (``<log folder>/<algo>/<env>_<id>/``) without running code from them."""

import json
import os
import re
import shlex
import zipfile
from pathlib import Path
from typing import Any

import yaml


class RunFileLoader(yaml.SafeLoader):
    """
    Reads the ``args.yml`` / ``config.yml`` the zoo writes into a run folder without running any code from it: the
    zoo dumps an ``OrderedDict`` (read as a dict) of plain values and tuples; any other Python tag (which a YAML
    ``UnsafeLoader`` would import and call, so that a shared run folder could run commands on the reader's machine) is
    read as the text ``<python/...>``.
    """


def _ordered_dict(loader: RunFileLoader, node: yaml.Node) -> dict[str, Any]:
    arguments = loader.construct_sequence(node, deep=True)  # type: ignore[arg-type]
    return dict(arguments[0]) if arguments else {}


RunFileLoader.add_constructor("tag:yaml.org,2002:python/object/apply:collections.OrderedDict", _ordered_dict)
RunFileLoader.add_constructor(
    "tag:yaml.org,2002:python/tuple",
    lambda loader, node: tuple(loader.construct_sequence(node, deep=True)),  # type: ignore[arg-type]
)
RunFileLoader.add_multi_constructor("tag:yaml.org,2002:python/", lambda loader, suffix, node: f"<python/{suffix}>")


def saved_yaml(run: Path, name: str) -> dict[str, Any]:
    """:return: the ``<env>/<name>`` file (``args.yml`` or ``config.yml``) the zoo saved into a run folder, {} if none"""
    path = next(run.glob(f"*/{name}"), None)
    return {} if path is None else dict(yaml.load(path.read_text(), Loader=RunFileLoader))


def run_env_kwargs(run: Path) -> dict[str, Any]:
    """
    :return: the ``env_kwargs`` a zoo run trained with: those of its command line (``--env-kwargs``, in ``args.yml``),
        which the zoo uses over the yml entry's, else the yml entry's (``config.yml``), {} if neither
    """
    env_kwargs = saved_yaml(run, "args.yml").get("env_kwargs") or saved_yaml(run, "config.yml").get("env_kwargs")
    return dict(env_kwargs) if isinstance(env_kwargs, dict) else {}


def saved_model_timesteps(path: Path) -> int | None:
    """:return: the ``num_timesteps`` of a model file saved by SB3 (its ``data`` entry), None if it cannot be read"""
    try:
        with zipfile.ZipFile(path) as archive:
            return int(json.loads(archive.read("data"))["num_timesteps"])
    except (OSError, KeyError, ValueError, TypeError, zipfile.BadZipFile):
        return None


def run_id(run: Path) -> int:
    """:return: the id of a zoo run folder ``<env>_<id>``"""
    return int(run.name.rsplit("_", 1)[1])


def zoo_runs(algo_folder: Path, env_name: str) -> list[Path]:
    """:return: the zoo run folders ``<env_name>_<id>`` of ``algo_folder``, by id"""
    pattern = re.compile(rf"{re.escape(env_name)}_\d+")
    return sorted((path for path in algo_folder.glob(f"{env_name}_*") if pattern.fullmatch(path.name)), key=run_id)


def run_command(run: Path) -> str | None:
    """
    :return: the command that trained a zoo run (the ``command.txt`` the zoo saved into it), with the interpreter
        written ``python`` and every absolute path relative to the working directory; None if the run saved none
    """
    saved = next(run.glob("*/command.txt"), None)
    if saved is None:
        return None
    words = shlex.split(saved.read_text())
    if not words:
        return None
    return shlex.join(["python"] + [os.path.relpath(word) if os.path.isabs(word) else word for word in words[1:]])


def continued_run(run: Path) -> Path | None:
    """
    :return: the run folder whose model a zoo run continued (``train -i <run>/<model>.zip``, its ``args.yml``'s
        ``trained_agent``, relative to the working directory as the zoo reads it), None for a run trained from scratch
    """
    trained_agent = saved_yaml(run, "args.yml").get("trained_agent") or ""
    return Path(trained_agent).parent if trained_agent else None


def run_chain(run: Path) -> list[Path]:
    """
    :return: the runs that a zoo run continues, oldest first, and the run itself (``train -i`` one after the other)
    :raises FileNotFoundError: when a continued run folder is gone
    """
    chain = [run]
    while (earlier := continued_run(chain[0])) is not None:
        if not earlier.is_dir():
            raise FileNotFoundError(f"{chain[0]} continues {earlier}, which does not exist (its model was moved?)")
        if earlier.resolve() in (path.resolve() for path in chain):
            raise ValueError(f"{chain[0]} continues {earlier}, a run of its own chain")
        chain.insert(0, earlier)
    return chain

"""
Atomic saves of models and sequence replay buffers.

Stable-Baselines3 writes ``model.save(path)`` and ``model.save_replay_buffer(path)`` straight into the final file,
so an interrupt or a crash during a (long) write leaves a truncated file where the last good checkpoint was.
Here the same SB3 serialization writes into a temporary file of the same folder, which replaces the final file
only once it is complete and on disk.
"""

import contextlib
import io
import os
import pathlib
import secrets
import warnings
from collections.abc import Iterable, Iterator


def resolve_save_path(path: str | pathlib.Path, suffix: str, verbose: int = 0) -> pathlib.Path:
    """
    The file that SB3's ``open_path(path, "w", verbose, suffix)`` would write, with the same conventions and
    warnings: ``.suffix`` is added to a name without one, a folder in the way is replaced by ``<path>_2``,
    missing parent folders are created, and a symbolic link is written through (its target is replaced).

    :param path: Path given by the user
    :param suffix: Suffix added when the name has none (``"zip"`` for models, ``"pkl"`` for replay buffers)
    :param verbose: Verbosity level: 2 warns when an existing file will be overwritten
    :return: Path of the file to write
    """
    path = pathlib.Path(path)
    if path.suffix == "":
        path = pathlib.Path(f"{path}.{suffix}")
    while path.is_dir():
        warnings.warn(f"Path '{path}' is a folder. Will save instead to {path}_2")
        path = pathlib.Path(f"{path}_2")
    if path.is_symlink():
        path = path.resolve()
    if not path.parent.is_dir():
        warnings.warn(f"Path '{path.parent}' does not exist. Will create it.")
        path.parent.mkdir(parents=True, exist_ok=True)
    elif path.is_file() and verbose >= 2:
        warnings.warn(f"Path '{path}' exists, will overwrite it.")
    return path


def _fsync_directory(folder: pathlib.Path) -> None:
    """
    Make a rename in ``folder`` durable. Best effort: Windows cannot open a folder as a file and some network file
    systems refuse to fsync one, which must not fail a save whose file is already complete under its final name.
    """
    if os.name != "posix":
        return
    with contextlib.suppress(OSError):
        descriptor = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(descriptor)
        finally:
            os.close(descriptor)


@contextlib.contextmanager
def atomic_save_target(
    path: str | pathlib.Path | io.BufferedIOBase, suffix: str, verbose: int = 0
) -> Iterator[str | pathlib.Path | io.BufferedIOBase]:
    """
    Give SB3's save functions a file object to write into, which replaces the final file only when the write is
    complete: the data goes to a temporary file in the same folder (``os.replace`` is only atomic within one file
    system), is flushed and fsync-ed, then renamed onto the final name. On any exception, ``KeyboardInterrupt``
    included, the temporary file is deleted and the previous final file is left as it was.

    :param path: Where the user asked to save (str or ``pathlib.Path``, resolved as SB3 does, see
        :func:`resolve_save_path`); a file object (``io.BufferedIOBase``) is yielded unchanged, as SB3 writes
        into it directly and the caller owns it
    :param suffix: Suffix added when the name has none (``"zip"`` or ``"pkl"``)
    :param verbose: Verbosity level: 2 warns when an existing file will be overwritten
    :return: Context manager yielding the object to pass to SB3's save function
    """
    if not isinstance(path, str | pathlib.Path):
        yield path
        return
    final_path = resolve_save_path(path, suffix, verbose)
    # Hidden, and not ending with the final suffix, so that globs such as "*.zip" never pick a half-written file
    temp_path = final_path.with_name(f".{final_path.name}.{secrets.token_hex(4)}.tmp")
    # Opened before the try: if it fails (the name exists), the file at that name is not ours to delete
    temp_file = open(temp_path, "xb")
    try:
        with temp_file:
            yield temp_file
            temp_file.flush()
            os.fsync(temp_file.fileno())
        os.replace(temp_path, final_path)
    except BaseException:
        temp_path.unlink(missing_ok=True)
        raise
    _fsync_directory(final_path.parent)


class ReplayIOMixin:
    """
    Atomic ``save`` / ``save_replay_buffer`` for the algorithms that use a sequence replay buffer; list it before
    ``OffPolicyAlgorithm`` in the bases. ``CheckpointCallback`` calls these methods, so its checkpoints are atomic too.
    """

    # Attribute provided by the algorithm
    verbose: int

    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """
        Save all the attributes of the object and the model parameters in a zip-file, atomically: an interrupted
        save leaves the previous file at ``path`` as it was.

        :param path: path to the file where the rl agent should be saved (``.zip`` is added to a name without suffix)
        :param exclude: name of parameters that should be excluded in addition to the default ones
        :param include: name of parameters that might be excluded but should be included anyway
        """
        with atomic_save_target(path, "zip") as target:
            super().save(target, exclude=exclude, include=include)  # type: ignore[misc]

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """
        Save the replay buffer as a pickle file, atomically: an interrupted save leaves the previous file at
        ``path`` as it was.

        :param path: Path to the file where the replay buffer should be saved (``.pkl`` is added to a name without
            suffix); if path is a str or pathlib.Path, the path is automatically created if necessary.
        """
        with atomic_save_target(path, "pkl", self.verbose) as target:
            super().save_replay_buffer(target)  # type: ignore[misc]

"""What a non-editable install (``pip install .``, a wheel) ships: setup.cfg's ``packages = find:`` only finds folders
with an ``__init__.py``, so a source folder without one would be missing from the installed package."""

from pathlib import Path

import sb3_tdmpc

PACKAGE_ROOT = Path(sb3_tdmpc.__file__).parent


def test_every_source_folder_is_a_package():
    folders = {path.parent for path in PACKAGE_ROOT.rglob("*.py") if "__pycache__" not in path.parts}
    assert PACKAGE_ROOT / "common" in folders
    missing = [folder for folder in folders if not (folder / "__init__.py").is_file()]
    missing = sorted(str(folder.relative_to(PACKAGE_ROOT.parent)) for folder in missing)
    assert not missing, f"source folders without __init__.py (not installed by `pip install .`): {missing}"


def test_replay_buffers_are_importable_from_common():
    from sb3_tdmpc.common import DictSequenceReplayBuffer, HerSequenceReplayBuffer, SequenceReplayBuffer

    assert issubclass(HerSequenceReplayBuffer, DictSequenceReplayBuffer)
    assert sb3_tdmpc.HerSequenceReplayBuffer is HerSequenceReplayBuffer and SequenceReplayBuffer.__module__.endswith("buffers")


def test_layers_import_downwards_only():
    # the import-linter contract of setup.cfg: envs <- common <- tdmpc / tdmpc2 (independent) <- commands
    import subprocess
    import sys

    root = PACKAGE_ROOT.parent
    command = [sys.executable, "-c", "from importlinter.cli import lint_imports_command; lint_imports_command()"]
    result = subprocess.run(command, cwd=root, capture_output=True, text=True, check=False)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-2000:]
    assert "1 kept, 0 broken" in result.stdout

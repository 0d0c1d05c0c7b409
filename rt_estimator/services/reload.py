"""Hot reload from the bus: which file a reload query may name, and what its answer may say.

Anyone who can reach the bus can ask an estimator to reload. So a query names a model
by **model id** or **file name**, looked up only in the configured ``reload_dirs``
(default: the served model's directory), never by a path; and its answer names files
by their name alone, so it tells nothing about the rest of the disk.
"""

from __future__ import annotations

import re
from pathlib import Path

from ..core.model import model_id_of
from ..estimation.config import EstimatorConfig

__all__ = ["find_model", "public_error", "reload_dirs"]

MODEL_ID = re.compile(r"[0-9a-f]{12}")
FILE_NAME = re.compile(r"[A-Za-z0-9_+-][A-Za-z0-9._+-]{0,200}\.npz")


def reload_dirs(config: EstimatorConfig) -> list[Path]:
    """Where a reload asked on the bus may load from."""
    dirs = config.reload_dirs or [str(Path(config.model or ".").parent)]
    return [Path(d).resolve() for d in dirs]


def find_model(asked: str, dirs: list[Path]) -> Path | str:
    """The file ``asked`` (a model id, or a file name with or without ``.npz``) names in
    ``dirs``, or why there is none (a text that names nothing outside ``dirs``)."""
    if MODEL_ID.fullmatch(asked):
        for d in dirs:
            for path in sorted(d.glob("*.npz")):
                if _inside(path, d) and model_id_of(path) == asked:
                    return path
        if not any(_inside(d / f"{asked}.npz", d) for d in dirs):
            return f"no model with id {asked} in the reload directories"
    name = asked if asked.endswith(".npz") else f"{asked}.npz"
    if not FILE_NAME.fullmatch(name):
        return ("not a model id or a file name: ask for a model id (12 hex digits) or the name "
                "of a file (A-Z a-z 0-9 . _ - +, no path) in the reload directories")  # fmt: skip
    for d in dirs:
        if _inside(d / name, d):
            return d / name
    return f"no model file {name} in the reload directories"


def _inside(path: Path, directory: Path) -> bool:
    """A regular file in ``directory``, and still there once symlinks are followed."""
    return path.is_file() and path.resolve().parent == directory


def public_error(exc: BaseException, path: Path) -> str:
    """Why ``path`` did not load, naming the file but not where it lives."""
    text = (str(exc) or type(exc).__name__).replace(str(path), path.name)
    return text if text.startswith(path.name) else f"{path.name}: {text}"

"""Finding and reading the TOML files under ``configs/<kind>`` (robots, scenarios, training)."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

from ._toml import tomllib
from .errors import ConfigNotFoundError, DataFileError


def search_paths(kind: str) -> list[Path]:
    """Folders searched for ``NAME.toml`` of a kind (``"robots"``, ``"scenarios"``), in order.

    ``$CTCR_EST_CONFIGS/<kind>`` if set, the repository's ``configs/<kind>`` (source checkout or
    editable install), then ``<prefix>/share/ctcr-est/configs/<kind>`` (wheel install).
    """
    paths = []
    env = os.environ.get("CTCR_EST_CONFIGS")
    if env:
        paths.append(Path(env) / kind)
    paths.append(Path(__file__).resolve().parent.parent / "configs" / kind)
    paths.append(Path(sys.prefix) / "share" / "ctcr-est" / "configs" / kind)
    return paths


def available(kind: str) -> list[str]:
    """Names of the ``<kind>`` files found on :func:`search_paths`."""
    names: set[str] = set()
    for folder in search_paths(kind):
        if folder.is_dir():
            names.update(p.stem for p in folder.glob("*.toml"))
    return sorted(names)


def read_config(
    kind: str, label: str, name_or_path: str | os.PathLike[str]
) -> tuple[Path, dict[str, Any]]:
    """Resolve a name (in ``configs/<kind>``) or a path and parse the TOML.

    ``label`` names the kind in messages (``"robot"``, ``"scenario"``).

    Raises
    ------
    ConfigNotFoundError
        Not found or not a file (a :class:`DataFileError` and a :class:`ConfigurationError`).
    DataFileError
        Not valid TOML.
    """
    text = os.fspath(name_or_path)
    path = Path(text)
    if not (path.suffix == ".toml" or path.exists()):
        for folder in search_paths(kind):
            candidate = folder / f"{text}.toml"
            if candidate.is_file():
                path = candidate
                break
        else:
            raise ConfigNotFoundError(
                f"{label} {text!r} not found: not a file, and not one of {available(kind)}"
            )
    if not path.is_file():
        raise ConfigNotFoundError(f"{label} file {str(path)!r} does not exist")
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise DataFileError(f"{label} file {str(path)!r} is not valid TOML: {err}") from err
    return path, data

"""Reading the project's YAML files with errors that name the file and the problem."""

from __future__ import annotations

from pathlib import Path

import yaml

from .errors import InputError


def load_yaml_mapping(path: Path, kind: str, required: tuple[str, ...] = ()) -> dict:
    """Parse a YAML file that must hold a mapping with ``required`` keys.

    Raises
    ------
    ValueError
        ``"<path>: cannot read <kind> file (...)"``, ``"<path>: not valid YAML (...)"``,
        ``"<path>: expected a mapping with ..."`` or ``"<path>: missing key '...'"``.
    """
    try:
        doc = yaml.safe_load(Path(path).read_text())
    except OSError as exc:
        raise InputError(f"{path}: cannot read {kind} file ({exc.strerror or exc})") from exc
    except yaml.YAMLError as exc:
        raise InputError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from exc
    if not isinstance(doc, dict):
        raise InputError(f"{path}: expected a mapping with {', '.join(required) or 'keys'}")
    for key in required:
        if key not in doc:
            raise InputError(f"{path}: missing key '{key}'")
    return doc

"""The small JSON file that describes a directory on disk (backbone meta.json, model model.json), read strictly."""

from __future__ import annotations

import json
from pathlib import Path


def read(path: Path, fmt: str, version: int, error: type[Exception], missing: str) -> dict:
    """The parsed record; `error` with a one-line message if it is missing, not JSON, or another format."""
    if not path.is_file():
        raise error(missing)
    try:
        record = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise error(f"{path} is not valid JSON: {e}") from None
    if not isinstance(record, dict) or record.get("format") != fmt:
        raise error(f"{path} is not a {fmt} file")
    if record.get("format_version") != version:
        raise error(f"{path}: unsupported format_version {record.get('format_version')!r} (this is v{version})")
    return record

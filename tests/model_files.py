"""Example model files edited for a test: the shared helper of the hostile-input tests."""

from __future__ import annotations

from pathlib import Path

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def example(tmp_path, name="diff_drive_compass.toml", edits=(), file="m.toml"):
    """An example model file with ``(old, new)`` text replacements, written to tmp_path."""
    text = (EXAMPLES / name).read_text()
    for old, new in edits:
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / file
    path.write_text(text)
    return path

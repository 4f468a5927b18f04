"""The model catalogue and the one way to turn a CLI string into a :class:`Model`."""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from ..model import Model
from .relative import relative
from .unicycle import unicycle


def _fish(**options) -> Model:
    from .fish import fish  # the 18-state model is heavier to build; load it on demand

    return fish(**options)


REGISTRY = {"unicycle": unicycle, "relative": relative, "fish": _fish}


def load_model(spec: str, **options) -> Model:
    """A catalogue model by name, or a user model from a ``.toml`` file path."""
    if spec in REGISTRY:
        return REGISTRY[spec](**options)
    if spec.endswith(".toml") or Path(spec).is_file():
        from ..modelfile import load_toml

        return load_toml(Path(spec))
    raise InputError(
        f"unknown model {spec!r}: choose one of {', '.join(REGISTRY)} or give a .toml model file"
    )


__all__ = ["REGISTRY", "load_model", "unicycle", "relative"]

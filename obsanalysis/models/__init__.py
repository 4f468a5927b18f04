"""The model catalogue and the one way to turn a CLI string into a :class:`Model`.

Light to import (no SymPy until a model is built): :mod:`obsanalysis.models.plants`, read
by the configuration and the report, lives here too.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
from pathlib import Path
from typing import TYPE_CHECKING

from ..errors import InputError
from .relative import relative
from .unicycle import unicycle

if TYPE_CHECKING:
    from ..model import Model


def _fish(**options) -> Model:
    from .fish import fish  # the 18-state model is heavier to build; load it on demand

    return fish(**options)


REGISTRY = {"unicycle": unicycle, "relative": relative, "fish": _fish}
"""Catalogue name -> builder (keyword options as :func:`option_names` lists)."""


def _builder(spec: str):
    if spec == "fish":
        from .fish import fish

        return fish
    return REGISTRY[spec]


def option_names(spec: str) -> tuple:
    """The keyword options (``model_options`` in a config) a catalogue model accepts."""
    sig = inspect.signature(_builder(spec))
    return tuple(n for n, p in sig.parameters.items()
                 if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY))


FILE_OPTIONS = ("range_output",)
"""The one model option a model file takes: ``range_output = "half_squared"`` or
``"range"`` (its ``range_form``, half-squared or as written), as the catalogue's."""


def load_model(spec: str, **options) -> Model:
    """A catalogue model by name, or a user model from a ``.toml`` file path.

    A model file takes the option ``range_output`` alone (:data:`FILE_OPTIONS`).
    Raises :class:`InputError` for options the model does not take, or of the wrong type.
    Models are immutable, so each is built once per process and options (a file: while
    its bytes are unchanged, :func:`_cached`): the runs of a study's batch share theirs.
    """
    try:
        frozen = tuple(sorted(options.items()))
        hash(frozen)
    except TypeError:  # an unhashable option value: built afresh (and refused there)
        return _build(spec, options)
    stamp = None
    if spec not in REGISTRY:
        from ..results import read_input_file

        try:  # the file's bytes, not its time stamp (an edit within a clock tick)
            path = Path(spec).resolve()
            text = read_input_file(path, "model file")
        except (InputError, OSError, ValueError):  # _build says what is wrong, in order
            return _build(spec, options)
        stamp = (str(path), hashlib.sha256(text.encode()).hexdigest())
    return _cached(spec, stamp, frozen)


@functools.lru_cache(maxsize=64)
def _cached(spec: str, stamp, options: tuple) -> Model:
    """:func:`_build` once per catalogue name and options, or model file (``stamp``: its
    resolved path and a hash of its bytes) and options."""
    return _build(spec, dict(options))


def _build(spec: str, options: dict) -> Model:
    if spec in REGISTRY:
        known = option_names(spec)
        unknown = sorted(set(options) - set(known))
        if unknown:
            raise InputError(f"model_options: {', '.join(unknown)} is not an option of "
                             f"model {spec!r} (options: {', '.join(known) or 'none'})")
        try:
            return REGISTRY[spec](**options)
        except (TypeError, AttributeError, KeyError) as e:
            raise InputError(f"model_options of {spec!r}: {e}") from None
    other = sorted(set(options) - set(FILE_OPTIONS))
    if other:
        raise InputError(f"model_options ({', '.join(other)}) apply to catalogue "
                         "models only; a model file sets its own values (it takes "
                         f"{', '.join(FILE_OPTIONS)})")
    if spec.endswith(".toml") or Path(spec).is_file():
        from .modelfile import load_toml

        return load_toml(Path(spec), **options)
    raise InputError(
        f"unknown model {spec!r}: choose one of {', '.join(REGISTRY)} or give a .toml model file"
    )


__all__ = ["REGISTRY", "load_model", "unicycle", "relative"]

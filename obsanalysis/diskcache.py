"""A small on-disk cache of pieces that are expensive and depend only on their inputs.

The report keeps its rendered pieces (figure SVGs, typeset equations, derivations) under
``<study>/report-cache/<kind>/<key>.<ext>``, so that re-rendering from cached runs takes
seconds; ``derive`` keeps the symbolic proofs of the metric identities, which hold for
every model, under the user cache (:func:`user_cache_root`). ``key`` is a SHA-256 of
everything the piece depends on (input run keys and file stamps, the piece's kind and
arguments, the package version and the source of the module that draws it). Entries
are written atomically (temporary file, then :func:`os.replace`), so an interrupted
render leaves either a whole entry or none. Each entry's first line is a
SHA-256 of the rest: an entry that was truncated or edited (a figure cut short, a
derivation whose rank was changed) is a miss and is rewritten, like an unreadable one.
Nothing here ever evaluates what it reads: entries are SVG text or JSON.
"""

from __future__ import annotations

import ast
import hashlib
import json
import os
from pathlib import Path

from ._version import __version__
from .results import OutputError, atomic_write_text

DIRNAME = "report-cache"
"""A study's report cache: ``<study>/report-cache``."""
_HEADER = "sha256:"


def user_cache_root() -> Path:
    """``$OBSANALYSIS_CACHE``, else ``~/.cache/obsanalysis``: compiled NLPs (``nmpc/``) and
    ``derive``'s proofs (``proofs/``)."""
    return Path(os.environ.get("OBSANALYSIS_CACHE") or Path.home() / ".cache" / "obsanalysis")


def _sha(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def digest(*parts) -> str:
    """A hex SHA-256 of ``parts`` serialised as canonical JSON (``str`` for the rest)."""
    text = json.dumps([__version__, *parts], sort_keys=True, default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:32]


def source_hash(*modules) -> str:
    """A hash of the source files of ``modules``: editing how a piece is drawn invalidates it."""
    h = hashlib.sha256()
    for m in modules:
        try:
            h.update(Path(m.__file__).read_bytes())
        except (OSError, TypeError, AttributeError):
            h.update(repr(m).encode())
    return h.hexdigest()[:16]


PACKAGE_DIR = Path(__file__).resolve().parent


def module_path(name: str) -> Path | None:
    """The source file of package module ``name`` (``obsanalysis.x.y``), or None."""
    parts = name.split(".")
    if parts[0] != PACKAGE_DIR.name:
        return None
    base = PACKAGE_DIR.joinpath(*parts[1:])
    for p in (base / "__init__.py", base.with_suffix(".py")):
        if p.is_file():
            return p
    return None


def imports_of(path: Path) -> set[str]:
    """The package modules that the source file ``path`` imports, anywhere in it (imports
    inside functions too), relative imports resolved. ``from pkg import name`` counts as
    an import of ``pkg.name`` when that is a module and of ``pkg`` otherwise: a package's
    ``__init__`` that runs first is not counted as an edge."""
    rel = path.resolve().relative_to(PACKAGE_DIR.parent).with_suffix("")
    package = list(rel.parts) if rel.name == "__init__" else list(rel.parts[:-1])
    if package and package[-1] == "__init__":
        package = package[:-1]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = package[:len(package) - node.level + 1] if node.level else []
            mod = ".".join([*base, *(node.module.split(".") if node.module else [])])
            subs = {f"{mod}.{a.name}" for a in node.names}
            subs = {s for s in subs if module_path(s) is not None}
            out.update(subs or {mod})
            if len(subs) < len(node.names):
                out.add(mod)
    return {m for m in out if module_path(m) is not None}


def closure_hash(*names: str) -> str:
    """A hash of the source of package modules ``names`` and of every package module they
    import, directly or not (computed from the imports, never listed by hand): editing any
    file that a computation runs invalidates what was cached of it."""
    seen, todo = set(), list(names)
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        todo.extend(imports_of(module_path(name)) - seen)
    h = hashlib.sha256()
    for name in sorted(seen):
        h.update(name.encode() + b"\0" + module_path(name).read_bytes())
    return h.hexdigest()[:16]


def file_stamp(path) -> list:
    """``[size, mtime_ns]`` of a file (``[None, None]`` if absent): a changed file is a miss."""
    try:
        st = Path(path).stat()
    except OSError:
        return [None, None]
    return [st.st_size, st.st_mtime_ns]


class DiskCache:
    """Text entries under ``root/<kind>/<key>.<ext>``; ``root=None`` disables caching.

    Attributes
    ----------
    hits, misses : int
        Counts of :meth:`get` calls that found, or did not find, an entry.
    """

    def __init__(self, root=None):
        self.root = None if root is None else Path(root)
        self.hits = 0
        self.misses = 0

    @classmethod
    def for_study(cls, study_dir) -> DiskCache:
        """The cache of a study directory (``<study>/report-cache``)."""
        return cls(Path(study_dir) / DIRNAME)

    def _path(self, kind: str, key: str, ext: str) -> Path:
        return self.root / kind / f"{key}.{ext}"

    def get(self, kind: str, key: str, ext: str = "txt") -> str | None:
        """The entry's text, or None when caching is off or there is no readable entry."""
        if self.root is None:
            return None
        try:
            raw = self._path(kind, key, ext).read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError):
            raw = ""
        head, _, text = raw.partition("\n")
        if head != _HEADER + _sha(text):
            self.misses += 1
            return None
        self.hits += 1
        return text

    def put(self, kind: str, key: str, text: str, ext: str = "txt") -> None:
        """Write an entry atomically; a cache that cannot be written is silently skipped."""
        if self.root is None:
            return
        path = self._path(kind, key, ext)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_text(path, f"{_HEADER}{_sha(text)}\n{text}")
        except (OSError, OutputError):
            pass

    def get_json(self, kind: str, key: str):
        """A JSON entry, or None when absent or unreadable (then it counts as a miss)."""
        text = self.get(kind, key, "json")
        if text is None:
            return None
        try:
            return json.loads(text)
        except ValueError:
            self.hits -= 1
            self.misses += 1
            return None

    def put_json(self, kind: str, key: str, value) -> None:
        """Write a JSON entry atomically."""
        self.put(kind, key, json.dumps(value, sort_keys=True), "json")

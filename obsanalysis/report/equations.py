"""LaTeX to inline SVG with ziamath: real mathematics offline, in the browser and the PDF.

No JavaScript and no fonts are needed to view the result (glyphs are SVG paths). An
expression ziamath cannot typeset falls back to its LaTeX source as escaped ``<code>``;
every fallback is recorded in :attr:`MathRenderer.failures` and listed in the report,
never hidden. Typeset SVGs are kept in an optional on-disk cache keyed by the LaTeX, the
size, display mode and the ziamath and package versions (typesetting is most of the
time of a re-render otherwise); failures are not cached.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from markupsafe import Markup, escape

from .cache import DiskCache, digest

_XML_DECL = re.compile(r"^\s*<\?xml[^>]*>\s*")


@dataclass
class MathRenderer:
    """Typesets LaTeX strings, caching by source and recording what could not be typeset.

    Parameters
    ----------
    size : float
        Base font size in points.
    max_chars : int
        Longer expressions are not typeset (ziamath's time grows steeply with nesting; the
        fish's 18-state dynamics would take minutes) but summarised, and listed in
        :attr:`skipped`.

    Attributes
    ----------
    failures : list of (str, str)
        ``(latex, reason)`` for each distinct expression shown as text instead.
    skipped : list of int
        Lengths of the expressions left out for their size.
    cache : obsanalysis.diskcache.DiskCache
        Where typeset SVGs are kept between renders (default: nowhere).
    """

    size: float = 13.0
    max_chars: int = 2000
    failures: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    cache: DiskCache = field(default_factory=DiskCache, repr=False)
    _cache: dict = field(default_factory=dict, repr=False)

    def __call__(self, latex: str | None, display: bool = False) -> Markup:
        """HTML for ``latex``: an ``<svg class="math">`` or, failing that, a ``<code>``."""
        if latex is None or str(latex).strip() == "":
            return Markup("")
        latex = str(latex)
        key = (latex, display)
        if key not in self._cache:
            self._cache[key] = self._render(latex, display)
        return self._cache[key]

    def _render(self, latex: str, display: bool) -> Markup:
        if len(latex) > self.max_chars:
            self.skipped.append(len(latex))
            return Markup('<span class="math-skipped">(an expression of {} characters of LaTeX, '
                          'too long to typeset here; <code>obsanalysis derive --format latex'
                          '</code> prints it)</span>').format(len(latex))
        key = digest("math", latex, display, self.size, _ziamath_version())
        svg = self.cache.get("math", key, "svg")
        try:
            if svg is None or not _plain_svg(svg):
                svg = _typeset(latex, self.size, display)
                self.cache.put("math", key, svg, "svg")
        except Exception as exc:  # noqa: BLE001 - any ziamath failure becomes a recorded fallback
            reason = f"{type(exc).__name__}: {exc}".strip()
            if (latex, reason) not in self.failures:
                self.failures.append((latex, reason))
            return Markup('<code class="math-fallback" title="not typeset: {}">{}</code>').format(
                reason, latex)
        cls = "math display" if display else "math inline"
        return Markup(f'<span class="{cls}" role="img" aria-label="{escape(latex)}">{svg}</span>')


_VERSION: list = []
# what ziamath never writes: a cached equation containing any of it is typeset again
# (the SVG goes into the page inline, so the cache must not be a way to inject markup)
_UNSAFE = re.compile(r"<\s*(?:script|foreignObject|iframe|object|embed|image|use)\b|"
                     r"\son\w+\s*=|javascript:|\bhref\s*=", re.IGNORECASE)


def _plain_svg(svg: str) -> bool:
    """True for a single inline ``<svg>`` made of shapes only (what ziamath produces)."""
    s = svg.strip()
    return s.startswith("<svg") and s.endswith("</svg>") and s.count("<svg") == 1 \
        and not _UNSAFE.search(s)


def _ziamath_version() -> str:
    if not _VERSION:
        from importlib import metadata

        try:
            _VERSION.append(metadata.version("ziamath"))
        except metadata.PackageNotFoundError:
            _VERSION.append("?")
    return _VERSION[0]


def _typeset(latex: str, size: float, display: bool) -> str:
    """ziamath SVG text for ``latex`` with plain paths (no ``<symbol>`` ids to collide)."""
    import ziamath

    saved = ziamath.config.svg2
    ziamath.config.svg2 = False  # ids of shared glyph symbols would collide across inline SVGs
    try:
        svg = ziamath.Latex(latex, size=size, inline=not display).svg()
    finally:
        ziamath.config.svg2 = saved
    if "<svg" not in svg:
        raise ValueError("ziamath returned no SVG")
    return _XML_DECL.sub("", svg)

"""The configuration appendix: the resolved configuration (as JSON and as a flat
table), the settings the paper leaves open with the values our runs used, each model's
parameter notes (values, units, provenance) and the versions of the toolchain.

Partial: ``configuration.html.j2``.
"""

from __future__ import annotations

import json

from ...settings import flatten
from ..context import Context, model_facts
from ..load import Study

# the paper's setup_from_paper.not_given (used when study.json does not carry it)
NOT_GIVEN = ["simulation duration", "initial states", "noise standard deviations",
             "moving-target trajectory", "EKF process noise", "target trajectory in fish runs"]


# where each open assumption lives in a run's resolved configuration, and the target
# whose runs show it (None: any); an item that concerns one model alone names it in that
# model's facts (study.json "models": "not_given", from its plant spec)
NOT_GIVEN_KEYS = {
    "simulation duration": (None, ("duration", "dt")),
    "initial states": (None, ("x0", "u0", "x0_est", "P0", "est_init_std", "x0_spread")),
    "noise standard deviations": (None, ("range_std", "state_std", "noise")),
    "moving-target trajectory": ("moving", ("target_speed", "target_radius",
                                            "target_trajectory")),
    "EKF process noise": (None, ("process_std", "Q")),
    "target trajectory in fish runs": (None, ("target", "target_trajectory")),
}


def _find_key(obj, names):
    """First value under any of ``names`` anywhere in a nested dict (depth-first)."""
    if isinstance(obj, dict):
        for n in names:
            if n in obj:
                return obj[n]
        for v in obj.values():
            got = _find_key(v, names)
            if got is not None:
                return got
    return None


def _value_words(v) -> str:
    """A parameter value as text: ``22``, ``-0.095 to 0.095``."""
    if isinstance(v, (list, tuple)) and len(v) == 2:
        return f"{_value_words(v[0])} to {_value_words(v[1])}"
    try:
        return f"{float(v):.4g}"
    except (TypeError, ValueError):
        return "" if v is None else str(v)


def _parameter_rows(table: list) -> list:
    """``[{name, value, unit, provenance}]`` (text) of a parameter-notes table."""
    out = []
    for p in table:
        if not isinstance(p, dict):
            continue
        value = _value_words(p.get("value"))
        if p.get("closed_loop_value") is not None:
            value += f" (closed loop: {_value_words(p['closed_loop_value'])})"
        out.append({"name": str(p.get("name")), "value": value,
                    "unit": str(p.get("unit") or ""),
                    "provenance": f"[{p.get('tag')}] {p.get('reason', '')}".strip()})
    return out


def _names_only(notes: dict) -> list:
    """The rows of an older study's notes, which stored the names alone."""
    assumed = _find_key(notes, ("assumed_parameters", "ASSUMED_PARAMETERS"))
    prov = _find_key(notes, ("parameter_provenance", "PARAMETER_PROVENANCE", "provenance"))
    prov = prov if isinstance(prov, dict) else {}
    items = list(assumed.items()) if isinstance(assumed, dict) else \
        [(k, None) for k in (assumed or prov)]

    def words(p):  # a Provenance(tag, reason) arrives as a pair
        return " ".join(f"[{p[0]}]" if i == 0 else str(x) for i, x in enumerate(p)) \
            if isinstance(p, (list, tuple)) else str(p)
    return [{"name": str(k), "value": _value_words(v), "unit": "",
             "provenance": words(prov.get(k, ""))} for k, v in items]


NOTES_SUFFIX = "_assumptions"
"""study.json keys ``<model>_assumptions`` hold a plant's parameter notes."""


def parameter_tables(study: Study) -> list:
    """Each model's parameter notes (``<model>_assumptions`` in study.json, from its plant
    spec's ``notes``) as ``[{model, slug, title, note, rows}]``, for the models of the
    study's tables; a study of this version stores every value and unit, an older one
    the names alone."""
    out = []
    for model in dict.fromkeys(t.model for t in study.tables):
        key = model_facts(study, model).get("notes_key") or f"{model}{NOTES_SUFFIX}"
        notes = study.raw.get(key)
        if not isinstance(notes, dict):
            continue
        table = notes.get("parameters")
        rows = _parameter_rows(table) if isinstance(table, list) and table \
            else _names_only(notes)
        if rows:
            out.append({"model": model, "slug": key[:-len(NOTES_SUFFIX)],
                        "title": str(notes.get("title") or
                                     f"{model.capitalize()} parameters are assumptions"),
                        "note": str(notes.get("note") or ""), "rows": rows})
    return out


def _representative(study: Study, want: str | None) -> dict:
    """A resolved run configuration of a table matching ``want`` (a target or a model)."""
    for t in study.tables:
        if want in (None, t.target, t.model):
            for r in t.runs:
                if r.ok:
                    return flatten(r.summary.get("config"))
            default = (study.raw.get("default_configs") or {}).get(t.model)
            if default:
                return flatten(default)
    return {}


def _assumptions(study: Study) -> list:
    """Each setting the paper leaves open, with our value and what the study says about it."""
    setup = study.raw.get("setup_from_paper") or study.raw.get("paper_setup") or {}
    notes = study.raw.get("assumptions")
    notes = notes if isinstance(notes, dict) else {}
    out = []
    owner = {item: m for m in dict.fromkeys(t.model for t in study.tables)
             for item in model_facts(study, m).get("not_given") or ()}
    for item in study.raw.get("not_given") or setup.get("not_given") or NOT_GIVEN:
        want, keys = NOT_GIVEN_KEYS.get(item, (None, ()))
        cfg = _representative(study, owner.get(item, want))
        value = {k: cfg[k] for k in keys if k in cfg}
        out.append({"item": item, "value": value or None,
                    "notes": [notes[k] for k in keys if k in notes],
                    "source": "run configuration" if value else "not recorded"})
    return out


def _toolchain() -> dict:
    from importlib import metadata

    out = {}
    for name in ("jinja2", "matplotlib", "weasyprint", "ziamath", "numpy"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


# shown in their own tables above the appendix (and every "<model>_assumptions")
_CONFIG_SHOWN = ("assumptions", "not_given", "paper_notes", "models")


def _flat_value(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, (list, tuple)):
        if all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
            return "[" + ", ".join(f"{x:.4g}" for x in v) + "]"
        if all(isinstance(x, str) for x in v):
            return "; ".join(v)
        return json.dumps(v, default=str)
    return "null" if v is None else str(v)


def config_rows(config: dict, prefix: str = "") -> list:
    """The configuration flattened to ``[(dotted key, value text)]``, sorted, for a compact
    appendix table (numbers to 4-6 digits, numeric lists on one line)."""
    rows = []
    for k in sorted(config, key=str):
        if not prefix and (k in _CONFIG_SHOWN or str(k).endswith(NOTES_SUFFIX)):
            continue
        v = config[k]
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v:
            rows += config_rows(v, key + ".")
        else:
            rows.append((key, _flat_value(v)))
    return rows


def build_configuration(ctx: Context) -> dict:
    """The resolved configuration, the paper's open assumptions, the models' parameter
    notes, versions (for a report of sweeps alone: the sweeps' settings)."""
    study = ctx.study
    run_assumptions = [] if isinstance(study.raw.get("assumptions"), dict) else \
        [str(a) for a in study.raw.get("assumptions") or []]
    for t in study.tables:
        for r in t.runs:
            for a in flatten((r.summary or {}).get("config")).get("assumptions", []) \
                    if r.ok else []:
                if a not in run_assumptions:
                    run_assumptions.append(a)
    config = study.config
    if not study.tables:  # a report of sweeps alone: their own resolved settings
        config = {f"{sw.label} {sw.target} {sw.metric}": sw.raw.get("base_config") or {}
                  for sw in ctx.extra.get("sweeps") or []}
    return {
        "config_json": json.dumps(config, indent=2, sort_keys=True, default=str),
        "config_rows": config_rows(config),
        "assumptions": _assumptions(study) if study.tables else [],
        "run_assumptions": run_assumptions,
        "parameters": parameter_tables(study),
        "versions": study.versions, "toolchain": _toolchain(),
    }

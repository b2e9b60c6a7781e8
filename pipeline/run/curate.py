"""Curation rules that act on a whole run: licences, the labels-only fidelity figures, near-duplicates.

* ``licence_rule``: ``--licenses cc-by-4.0,cc0-1.0`` keeps only those licences (compared after
  ``normalize_licence``: lower case, spaces and underscores as '-', a 'cc ' prefix and version kept),
  others become ``filtered`` with reason ``licence: ...`` before any work is spent on them.
* ``fidelity_rule``: ``--min-face-recall``, ``--min-face-precision``, ``--max-collision-rate`` on
  the figures the sample stage records (``pipeline.eval.fidelity``); a filtered asset keeps its
  row in ``assets.parquet`` but not in the shards. Thresholds are applied on the driver, so changing
  them recomputes nothing.
* ``filter_report``: for a run already done, what each threshold would remove (assets and faces)
  and the worst decile of face recall and precision in what remains (``lato curate DIR``).
* near-duplicates: ``pipeline.geometry.neardup`` gives each mesh a groupable key;
  ``pipeline.run.decide.mark_near_duplicates`` compares only assets that share a key, each with the
  earlier ones (``NearDuplicateIndex``, which a run also feeds while it normalizes, so it need not
  wait for the whole run before sampling), and marks later copies ``duplicate`` with
  ``duplicate_of`` and ``similarity``. The run applies the fidelity thresholds the same way
  (``decide.apply_fidelity_filters``, with ``fidelity_rule``'s reasons).
"""

from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass

from pipeline.errors import AssetStatus
from pipeline.eval.fidelity import FIDELITY_RULES, worst_decile
from pipeline.run.records import AssetRecord

__all__ = ["CurationConfig", "normalize_licence", "licence_rule", "fidelity_rule", "filter_report",
           "format_filter_report"]


@dataclass(frozen=True)
class CurationConfig:
    """Run-level curation (part of the manifest's config; applied on the driver)."""

    licenses: tuple[str, ...] | None = None  # None: every licence
    min_face_recall: float | None = None
    min_face_precision: float | None = None
    max_collision_rate: float | None = None
    near_duplicates: bool = True

    def __post_init__(self):
        if self.licenses is not None:
            licences = sorted({normalize_licence(x) for x in self.licenses if x.strip()})
            object.__setattr__(self, "licenses", tuple(licences))
        for name, _, _, option in FIDELITY_RULES:
            value = getattr(self, name)
            if value is not None and not (0.0 <= value <= 1.0):
                raise ValueError(f"{option} must lie in [0, 1], got {value}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["licenses"] = list(self.licenses) if self.licenses is not None else None
        return d


def normalize_licence(text: str) -> str:
    """A licence name in one spelling: 'CC-BY 4.0', 'cc_by_4.0', 'by' -> 'cc-by-4.0'; '' stays ''.

    Objaverse 1.0 annotations say e.g. 'by', 'by-sa', 'cc0' (Sketchfab's short names) or the long
    'Creative Commons Attribution'; Objaverse-XL says 'CC-BY 4.0' and the like.
    """
    t = re.sub(r"[\s_]+", "-", text.strip().lower())
    long_names = {"creative-commons-attribution": "cc-by-4.0", "creative-commons-zero": "cc0-1.0",
                  "cc0": "cc0-1.0", "public-domain": "cc0-1.0"}
    if t in long_names:
        return long_names[t]
    if re.fullmatch(r"by(-sa|-nd|-nc|-nc-sa|-nc-nd)?", t):  # Sketchfab short names
        return f"cc-{t}-4.0"
    t = re.sub(r"^cc-?(by|0)", lambda m: "cc-by" if m.group(1) == "by" else "cc0", t)
    t = re.sub(r"-?(\d)\.(\d)$", r"-\1.\2", t)
    return t


def licence_rule(licence: str, config: CurationConfig) -> str:
    """'licence: ...' when ``--licenses`` is given and ``licence`` is not among them, else ''."""
    if config.licenses is None:
        return ""
    norm = normalize_licence(licence)
    if norm in config.licenses:
        return ""
    shown = repr(licence) if licence else "none recorded"
    return f"licence: {shown} not in --licenses {','.join(config.licenses)}"


def fidelity_rule(record: AssetRecord, config: CurationConfig) -> str:
    """The first fidelity threshold the record breaks, as 'rule: detail', or ''."""
    for rule in FIDELITY_RULES:
        limit = getattr(config, rule.field)
        value = getattr(record, rule.figure)
        if limit is None or value is None or (isinstance(value, float) and math.isnan(value)):
            continue
        if rule.removes(value, limit):
            return fidelity_reason(rule, value, limit)
    return ""


def fidelity_reason(rule, value: float, limit: float) -> str:
    """The reason of an asset that ``rule`` (a ``FidelityRule``) filtered: 'rule: figure value op limit (option)'."""
    op = "<" if rule.sense == "min" else ">"
    return f"{rule.field}: {rule.figure} {value:.4f} {op} {limit} ({rule.option})"


# --------------------------------------------------------------------------------------------- report


def filter_report(rows: list[dict], thresholds: dict[str, list[float]]) -> list[dict]:
    """What each threshold would remove from the sampled assets of a finished run (``rows`` of its
    ``assets.parquet``), without recomputing: one row per (rule, value) with assets and faces removed
    and the p10 of face recall and precision among the assets that remain. ``thresholds``: {config
    field: [values]}."""
    records = [AssetRecord.from_row(r) for r in rows]
    pool = [r for r in records if r.oracle_face_recall is not None
            and (r.status == AssetStatus.OK or r.reason.split(":")[0] in {f for f, *_ in FIDELITY_RULES})]
    rows = [_report_row("none", None, pool, pool)]
    for name, figure, sense, option in FIDELITY_RULES:
        for value in thresholds.get(name, []):
            keep = [r for r in pool if fidelity_rule(r, CurationConfig(**{name: value})) == ""]
            rows.append(_report_row(option, value, pool, keep))
    return rows


def _report_row(option, value, pool, keep) -> dict:
    kept = {id(r) for r in keep}
    removed = [r for r in pool if id(r) not in kept]
    return {"rule": option, "value": value, "assets": len(pool), "removed_assets": len(removed),
            "removed_faces": sum(int(r.n_faces or 0) for r in removed),
            "faces": sum(int(r.n_faces or 0) for r in pool),
            "p10_face_recall": worst_decile([r.oracle_face_recall for r in keep]),
            "p10_face_precision": worst_decile([r.oracle_face_precision for r in keep])}


def format_filter_report(rows: list[dict]) -> str:
    """A Markdown table of ``filter_report`` rows."""
    out = ["| rule | threshold | assets removed | faces removed | p10 face recall (kept) | p10 face precision (kept) |",
           "|---|---|---|---|---|---|"]
    for r in rows:
        pct = 100 * r["removed_faces"] / r["faces"] if r["faces"] else 0.0
        fmt4 = lambda x: "–" if x is None else f"{x:.4f}"  # noqa: E731
        out.append(f"| {r['rule']} | {'' if r['value'] is None else r['value']} | {r['removed_assets']} of "
                   f"{r['assets']} | {r['removed_faces']:,} ({pct:.1f}%) | {fmt4(r['p10_face_recall'])} | "
                   f"{fmt4(r['p10_face_precision'])} |")
    return "\n".join(out)

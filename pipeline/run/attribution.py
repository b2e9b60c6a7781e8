"""``lato attribution``: the list CC-BY asks of anyone who redistributes a derived dataset.

One entry per ok asset of a dataset folder: uid (else asset id), name (else source), source and
licence, in input order; Markdown (``.md``) or CSV (``.csv``) chosen by the output's extension.
"""

from __future__ import annotations

import csv
import os

from pipeline.errors import AssetStatus
from pipeline.format import layout

__all__ = ["attribution_rows", "write_attribution"]

COLUMNS = ("uid", "name", "source", "license")


def attribution_rows(out_dir: str) -> list[dict]:
    """{uid, name, source, license} of every ok asset in ``out_dir``, in input order."""
    records = sorted((r for r in layout.read_assets(out_dir) if r["status"] == AssetStatus.OK),
                     key=lambda r: r["input_index"])
    return [{"uid": r.get("uid") or r["asset_id"], "name": r.get("name") or "", "source": r.get("source") or "",
             "license": r.get("license") or "unknown"} for r in records]


def _md_cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def write_attribution(out_dir: str, path: str) -> int:
    """Write the attribution list to ``path`` (.md or .csv); return the number of assets listed."""
    rows = attribution_rows(out_dir)
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".md", ".csv"):
        raise ValueError(f"--out must end in .md or .csv, got {path!r}")
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w", newline="", encoding="utf-8") as fh:
        if ext == ".csv":
            w = csv.DictWriter(fh, fieldnames=COLUMNS)
            w.writeheader()
            w.writerows(rows)
        else:
            fh.write("# Attribution\n\nThis dataset is derived from the following assets; each keeps its licence.\n\n")
            fh.write("| uid | name | source | licence |\n|---|---|---|---|\n")
            for r in rows:
                fh.write("| " + " | ".join(_md_cell(r[c]) for c in COLUMNS) + " |\n")
    os.replace(tmp, path)
    return len(rows)

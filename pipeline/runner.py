"""In-process runs of the stages over a list of inputs, with a progress bar and a summary."""

from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass, field

from tqdm import tqdm

from pipeline import dataset
from pipeline.inputs import expand_inputs
from pipeline.normalize import NormalizeConfig, mark_duplicates, normalize_asset, preload


@dataclass
class Summary:
    """What a run did: counts by status, the commonest failure reasons, the bytes it wrote."""

    counts: Counter
    reasons: Counter
    bytes_written: int = 0
    out_dir: str = ""
    extra: dict = field(default_factory=dict)

    @classmethod
    def of(cls, records: list[dict], out_dir: str, files: list[str]) -> "Summary":
        counts = Counter(r["status"] for r in records)
        reasons = Counter(_reason_kind(r["reason"]) for r in records if r["status"] == "failed")
        size = sum(os.path.getsize(f) for f in files if os.path.exists(f))
        return cls(counts=counts, reasons=reasons, bytes_written=size, out_dir=out_dir)

    def text(self) -> str:
        total = sum(self.counts.values())
        parts = ", ".join(f"{self.counts.get(s, 0)} {s}" for s in ("ok", "failed", "filtered", "duplicate"))
        lines = [f"{total} assets: {parts}", f"wrote {self.bytes_written / 2**20:.1f} MiB to {self.out_dir}"]
        lines += [f"{k}: {v}" for k, v in self.extra.items()]
        if self.reasons:
            lines.append("most common failure reasons:")
            lines += [f"  {n:5d}  {reason}" for reason, n in self.reasons.most_common(5)]
        return "\n".join(lines)


def _reason_kind(reason: str) -> str:
    """A reason with file-specific numbers and paths cut, so that like failures group together."""
    return reason.split(":")[0] if ":" in reason[:60] else reason[:80]


def run_normalize(inputs: list[str], out_dir: str, config: NormalizeConfig) -> Summary:
    """Normalize every input asset; write DIR/assets.parquet and DIR/meshes/."""
    refs = expand_inputs(inputs)
    preload()
    records, meshes = [], {}
    with tqdm(total=len(refs), desc="normalize", unit="asset", dynamic_ncols=True) as bar:
        for ref in refs:
            record, mesh = normalize_asset(ref, config)
            records.append(record)
            if mesh is not None:
                meshes[ref.index] = mesh
            bar.update(1)
            bar.set_postfix(failed=sum(r["status"] == "failed" for r in records))
    mark_duplicates(records)
    ok = [r for r in records if r["status"] == "ok"]
    where = dataset.write_meshes(out_dir, [(r, meshes[r["input_index"]].vertices, meshes[r["input_index"]].faces) for r in ok])
    for r in ok:
        r["mesh_file"] = where[r["asset_id"]]
    files = [dataset.write_assets(out_dir, records)] + [os.path.join(out_dir, p) for p in set(where.values())]
    return Summary.of(records, out_dir, files)

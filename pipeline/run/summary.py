"""What a run reports: ``manifest.json``'s content (``manifest``) and the ``Summary`` the command
prints and ``run.json`` keeps (counts by status, the commonest failure reasons, bytes written,
timings).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from pipeline.errors import AssetStatus
from pipeline.format.manifest import code_version, manifest_json
from pipeline.run.config import RunConfig
from pipeline.run.workdir import library_versions, stage_code_version

__all__ = ["Summary", "manifest", "summarize"]


@dataclass
class Summary:
    """What a run did: counts by status, the commonest failure reasons, bytes written, timings."""

    counts: Counter
    reasons: Counter
    bytes_written: int = 0
    out_dir: str = ""
    timing: dict = field(default_factory=dict)

    def text(self) -> str:
        total = sum(self.counts.values())
        parts = ", ".join(f"{self.counts.get(s, 0)} {s}" for s in tuple(AssetStatus))
        lines = [f"{total} assets: {parts}", f"wrote {self.bytes_written / 2**20:.1f} MiB to {self.out_dir}"]
        lines += [f"{k}: {v}" for k, v in self.timing.items()]
        if self.reasons:
            lines.append("most common failure reasons:")
            lines += [f"  {n:5d}  {reason}" for reason, n in self.reasons.most_common(5)]
        return "\n".join(lines)


def manifest(totals: dict, files: dict, config: RunConfig) -> dict:
    """The run's ``manifest.json`` (``pipeline.format.manifest``): its config, files, counts and versions."""
    return manifest_json(
        config=config.to_dict(), config_hash=config.content_hash(), files=files,
        asset_counts=totals["counts"], points=totals["points"],
        code_version=code_version(), stage_code_version=stage_code_version(), libraries=library_versions())


def summarize(totals: dict, n: int, out_dir: str, files: dict[str, list[dict]], wall: float, executor) -> Summary:
    """What the run did (``Summary``): ``assemble``'s totals, ``n`` inputs, the packed ``files``, the wall time."""
    written = sum(f["bytes"] for group in files.values() for f in group)
    cores = getattr(executor, "n_workers", 1)
    timing = {"wall seconds": round(wall, 2), "workers": cores,
              "assets per second": round(n / wall, 3) if wall else None,
              "assets per second per core": round(n / wall / cores, 3) if wall else None,
              "mean per-asset compute seconds": round(totals["compute"] / max(n, 1), 3)}
    shards = files.get("shards")
    if shards:
        if totals["shard_points"]:  # a --no-samples run stores none
            timing["shard bytes per point"] = round(sum(f["bytes"] for f in shards) / totals["shard_points"], 3)
        rows = sum(f["rows"] for f in shards)
        timing["shard bytes per asset"] = round(sum(f["bytes"] for f in shards) / max(rows, 1))
    return Summary(counts=Counter(totals["counts"]), reasons=totals["reasons"], bytes_written=written, out_dir=out_dir,
                   timing=timing)

"""Training time and loss of finished runs, from their ``log.csv`` (VAE or flow run folders).

    .venv/bin/python bench/run_time.py out/vae-compact out/flow-structure out/flow-latent

Minutes = the sum over log rows of ``sec_per_step`` x the steps since the previous row (the time the
training steps took, without start-up); loss = the first logged value and the mean of the last 100
steps' rows.
"""

from __future__ import annotations

import csv
import os
import sys


def summary(run: str) -> str:
    with open(os.path.join(run, "log.csv")) as fh:
        rows = list(csv.DictReader(fh))
    seconds, prev = 0.0, 0
    for r in rows:
        step = int(r["step"])
        seconds += float(r["sec_per_step"]) * (step - prev)
        prev = step
    last = [float(r["loss"]) for r in rows if int(r["step"]) > prev - 100]
    return (f"{run}: {prev} steps, {seconds / 60:.1f} min of training, loss {float(rows[0]['loss']):.2f} -> "
            f"{sum(last) / len(last):.2f} (mean of the last 100 steps)")


if __name__ == "__main__":
    for run in sys.argv[1:] or ["out/vae-compact", "out/flow-structure", "out/flow-latent"]:
        print(summary(run))

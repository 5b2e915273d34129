"""Plot of the MAP / MCMC / PF comparison from the JSON files of ``bench_pf_tracking.py --out``.

One row of panels per scenario: 90 % coverage of the true joint coordinates and MPJPE against the time per
frame (log scale), one marker per backend configuration (PF: mean over seeds, bars = min-max). The dashed
line is the nominal 0.90.

Run::

    PYTHONPATH=. python benchmarks/plot_comparison.py golf.json walk.json golf_moves.json walk_moves.json \
        --out docs/comparison.png
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np


def load_rows(paths) -> list[dict]:
    rows = []
    for path in paths:
        rows.extend(json.loads(Path(path).read_text())["rows"])
    return rows


def label(row: dict) -> str:
    if row["backend"] != "pf":
        return row["backend"].upper()
    moves = row.get("move_steps", 0)
    return f"PF {row['particles']}" + (f" + {moves} moves" if moves else "")


def plot(rows: list[dict], out: Path) -> None:
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    # One colour per configuration in every panel (MAP has no coverage, so the colour cycle cannot be used).
    labels = list(dict.fromkeys(label(r) for r in rows))
    colours = dict(zip(labels, plt.rcParams["axes.prop_cycle"].by_key()["color"] * 2))
    fig, axes = plt.subplots(len(scenarios), 2, figsize=(10, 3.6 * len(scenarios)), squeeze=False)
    for ax_row, scenario in zip(axes, scenarios):
        groups: dict[str, list[dict]] = {}
        for r in rows:
            if r["scenario"] == scenario:
                groups.setdefault(label(r), []).append(r)
        for ax, key, name in ((ax_row[0], "coverage_90", "90 % coverage"), (ax_row[1], "mpjpe_mm", "MPJPE (mm)")):
            for text, group in groups.items():
                values = np.array([g[key] for g in group], dtype=float)
                if np.all(np.isnan(values)):
                    continue
                ms = np.mean([g["ms_per_frame"] for g in group])
                mean = np.nanmean(values)
                err = [[mean - np.nanmin(values)], [np.nanmax(values) - mean]]
                ax.errorbar(ms, mean, yerr=err, fmt="o", capsize=3, label=text, color=colours[text])
            ax.set_xscale("log")
            ax.set_xlabel("time per frame (ms)")
            ax.set_ylabel(name)
            ax.set_title(f"{scenario}: {name}")
            ax.grid(True, alpha=0.3)
            if key == "coverage_90":
                ax.axhline(0.9, color="k", ls="--", lw=1)
                ax.set_ylim(0, 1)
        ax_row[1].legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("json", nargs="+", type=Path, help="files written by bench_pf_tracking.py --out")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    plot(load_rows(args.json), args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

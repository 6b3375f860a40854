#!/usr/bin/env python3
"""The stress-set table of docs/refinement.md from `cargo xtask compare` per-scan CSVs.

Usage: scripts/stress_table.py target/stress [NAME ...]

Reads target/stress/NAME/csv/scans.csv for each set (default: every set there) and prints one
Markdown row per set and method: e_TE and e_RE mean / median / max over the scans with a pose,
failures (no pose), flagged (poses marked unreliable; '-' for methods that are not scored), and
the unflagged poses off by more than 5 cm or 5 deg, the share of reliable poses within 1 cm and
1 deg, and how many of the poses off by more than 5 cm or 5 deg are flagged. Standard library only.
"""
import csv
import statistics
import sys
from pathlib import Path

METHODS = ["letr3d-paper", "letr3d-robust", "letr3d-refined", "classic", "classic-refined"]
ORDER = ["close", "tall-clutter", "neighbour", "dark", "oblique", "flange", "draft", "rounded", "ideal"]


def fmt(values):
    if not values:
        return "-"
    return f"{statistics.mean(values):.2f} / {statistics.median(values):.2f} / {max(values):.2f}"


def main():
    root = Path(sys.argv[1] if len(sys.argv) > 1 else "target/stress")
    names = sys.argv[2:] or [n for n in ORDER if (root / n / "csv" / "scans.csv").exists()]
    print("| condition | solver | e_TE mean / median / max (cm) | e_RE mean / median / max (deg) "
          "| failures | flagged | unflagged > 5 cm or 5 deg | reliable within 1 cm, 1 deg "
          "| > 5 cm or 5 deg flagged |")
    print("|---|---|---|---|---:|---:|---:|---:|---:|")
    for name in names:
        rows = list(csv.DictReader(open(root / name / "csv" / "scans.csv", newline="")))
        for method in METHODS:
            mine = [r for r in rows if r["method"] == method]
            if not mine:
                continue
            ok = [r for r in mine if not r["failure"] and r["e_te_cm"]]
            te = [float(r["e_te_cm"]) for r in ok]
            re_ = [float(r["e_re_deg"]) for r in ok]
            scored = method.startswith("letr3d")
            flagged = sum(r["reliable"] == "false" for r in ok) if scored else "-"
            gross = (
                sum(
                    r["reliable"] == "true"
                    and (float(r["e_te_cm"]) > 5 or float(r["e_re_deg"]) > 5)
                    for r in ok
                )
                if scored
                else "-"
            )
            rates = ["-", "-"]
            if scored:
                near = lambda r: float(r["e_te_cm"]) <= 1 and float(r["e_re_deg"]) <= 1
                far = [r for r in ok if float(r["e_te_cm"]) > 5 or float(r["e_re_deg"]) > 5]
                rel = [r for r in ok if r["reliable"] == "true"]
                if rel:
                    rates[0] = f"{100 * sum(map(near, rel)) / len(rel):.0f}% of {len(rel)}"
                rates[1] = (f"{sum(r['reliable'] == 'false' for r in far)} of {len(far)}"
                            if far else "none")
            print(f"| {name} | {method} | {fmt(te)} | {fmt(re_)} | {len(mine) - len(ok)} "
                  f"| {flagged} | {gross} | {rates[0]} | {rates[1]} |")


if __name__ == "__main__":
    main()

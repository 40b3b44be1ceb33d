#!/usr/bin/env python3
"""Summarises experiments/generations.sh: one row per generation, arm and fine-tuning seed.

Reads the `drfsearch eval --critical --compare --json` outputs in OUT/tables (policy a = the
control, b = the arm) and prints, per row, paired counts on the held-out critical windows:
at-fault collisions of control and arm, the windows failing for one only, the exact McNemar
p-value (two-sided binomial test on the discordant windows), and the log-replay failures
(at-fault collisions or off-road) with the paired difference arm - control and its 95 %
interval (Newcombe's hybrid score interval for paired proportions, method 10 of Newcombe 1998).
The paper's columns follow with the same test. Standard library only.
"""

import json
import math
import sys
from pathlib import Path

# Per-window flags of the eval JSON: the at-fault column and the paper's columns.
AT_FAULT = "at_fault"
PAPER = ["collision_front", "collision_rear", "collision_side", "off_road", "interventions"]


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value: the binomial(b + c, 1/2) tail doubled, capped at 1."""
    n = b + c
    if n == 0:
        return 1.0
    k = min(b, c)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2 * tail)


def wilson(x: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    if n == 0:
        return (0.0, 1.0)
    p = x / n
    d = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / d
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (centre - half, centre + half)


def paired_difference(b: int, c: int, both: int, n: int, z: float = 1.959964):
    """Difference p_arm - p_control of paired proportions with Newcombe's 95 % interval.

    b: windows failing for the control only, c: for the arm only, both: for both, n: windows.
    """
    p1 = (both + b) / n  # control
    p2 = (both + c) / n  # arm
    l1, u1 = wilson(both + b, n, z)
    l2, u2 = wilson(both + c, n, z)
    d = p2 - p1
    # The correlation term of method 10 (phi of the 2x2 table, 0 when a margin is empty).
    a, dd = both, n - both - b - c
    denom = (a + b) * (c + dd) * (a + c) * (b + dd)
    phi = (a * dd - b * c) / math.sqrt(denom) if denom > 0 else 0.0
    lo = d - math.sqrt(
        max(0.0, (p2 - l2) ** 2 - 2 * phi * (p2 - l2) * (u1 - p1) + (u1 - p1) ** 2)
    )
    hi = d + math.sqrt(
        max(0.0, (u2 - p2) ** 2 - 2 * phi * (u2 - p2) * (p1 - l1) + (p1 - l1) ** 2)
    )
    return d, max(-1.0, lo), min(1.0, hi)


def flags(policy: dict, setting: str, column: str) -> list[bool]:
    return [bool(w.get(column, False)) for w in policy[setting]]


def pair(a: list[bool], b: list[bool]):
    only_a = sum(x and not y for x, y in zip(a, b))
    only_b = sum(y and not x for x, y in zip(a, b))
    both = sum(x and y for x, y in zip(a, b))
    return only_a, only_b, both


def log_replay_failures(policy: dict) -> list[bool]:
    lr = policy["log_replay"]
    return [bool(w.get(AT_FAULT, False)) or bool(w.get("off_road", False)) for w in lr]


def main(out: Path) -> None:
    tables = sorted((out / "tables").glob("g*-vs-control.json"))
    if not tables:
        sys.exit(f"no tables in {out / 'tables'}")
    print(f"# Held-out critical windows: {out}\n")
    print(
        "| generation | arm | seed | n | at-fault control | at-fault arm | only control | only arm "
        "| McNemar p | log-replay failures control / arm | difference (95 % CI) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    paper_rows = []
    for t in tables:
        g, arm, seed = t.stem.split("-vs-")[0].split("-")
        doc = json.loads(t.read_text())
        control, child = doc["policies"]
        n = len(control["critical"])
        af = pair(flags(control, "critical", AT_FAULT), flags(child, "critical", AT_FAULT))
        lr_a, lr_b = log_replay_failures(control), log_replay_failures(child)
        lb, lc, lboth = pair(lr_a, lr_b)
        d, lo, hi = paired_difference(lb, lc, lboth, n)
        print(
            f"| {g[1:]} | {arm} | {seed[1:]} | {n} | {af[0] + af[2]} | {af[1] + af[2]} | {af[0]} "
            f"| {af[1]} | {mcnemar_exact(af[0], af[1]):.2g} | {sum(lr_a)} / {sum(lr_b)} "
            f"| {100 * d:+.2f} pp ({100 * lo:+.2f}, {100 * hi:+.2f}) |"
        )
        cells = []
        for col in PAPER:
            for setting in ("critical", "log_replay"):
                a, b, both = pair(flags(control, setting, col), flags(child, setting, col))
                cells.append(f"{a + both}/{b + both} (p {mcnemar_exact(a, b):.2g})")
        paper_rows.append((g[1:], arm, seed[1:], cells))
    print("\nThe paper's columns, control / arm (exact McNemar p):\n")
    header = [f"{c} {s}" for c in PAPER for s in ("critical", "log-replay")]
    print("| generation | arm | seed | " + " | ".join(header) + " |")
    print("|---|---|---|" + "---|" * len(header))
    for g, arm, seed, cells in paper_rows:
        print(f"| {g} | {arm} | {seed} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "out/generations"))

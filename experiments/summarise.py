#!/usr/bin/env python3
"""Summarises experiments/generations.sh as markdown.

Reads OUT/evals/<policy>.json (`drfsearch eval --critical --json` of one policy on the held-out
picks: one flag per window and column, in pick order) and OUT/evals/topup/<policy>.json (the
same on the top-up scenes' picks), of which it keeps the first WINDOWS (argument, default
5 000) in scene then start order; OUT/evals/expert.json and its top-up (`drfsearch augment
--check-only --json`: the DRF ego's own flags on the same picks); OUT/evals/own/<policy>.json
(the policy on its own critical picks, OUT/own/<policy>-picks.json, paired window by window on
the kept windows), the learning curves OUT/g*/<arm>-s<seed>.csv, OUT/timings.txt and
OUT/runs.txt, and prints:

- the floor (the DRF ego) and the base policy on the held-out picks;
- per generation, arm and fine-tuning seed, against the control of the same seed and
  generation: at-fault collisions on the critical windows with the exact McNemar p-value, and
  log-replay failures (at-fault collisions or off-road) with the paired difference arm - control
  and its 95 % interval (Agresti-Min, as `drfsearch_sim::metrics::stats::paired_difference`);
- the paper's columns with the same test; collisions per nuPlan category;
- the power: the smallest difference of at-fault rates detected with probability 0.8 at
  alpha = 0.01 at the observed discordant rate (Connor 1987);
- own-critical rows: each searched policy on its own worst case, against the control's own
  worst case on the same windows;
- learning curves and timings.

Standard library only.
"""

import json
import math
import re
import sys
from pathlib import Path

AT_FAULT = "at_fault"
PAPER = ["collision_front", "collision_rear", "collision_side", "off_road", "aggressive_driving",
         "interventions"]
ALPHA = 0.01


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value: the binomial(b + c, 1/2) tail doubled, capped at 1."""
    n = b + c
    if n == 0:
        return 1.0
    k = min(b, c)
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n)


def normal_quantile(p: float) -> float:
    """Inverse of the standard normal CDF by bisection on erf (enough for a few digits)."""
    lo, hi = -10.0, 10.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if 0.5 * (1 + math.erf(mid / math.sqrt(2))) < p:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


Z95 = normal_quantile(0.975)


def wilson(k: int, n: int) -> tuple[float, float]:
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + Z95**2 / n
    centre = (p + Z95**2 / (2 * n)) / d
    half = Z95 * math.sqrt(p * (1 - p) / n + Z95**2 / (4 * n * n)) / d
    return (max(0.0, centre - half), min(1.0, centre + half))


def paired_difference(b: int, c: int, n: int) -> tuple[float, float, float]:
    """Rate of B minus rate of A on n paired windows, b failing only under A, c only under B:
    (c - b) / n with the Agresti-Min 95 % interval."""
    m = n + 2.0
    pb, pc = (b + 0.5) / m, (c + 0.5) / m
    d = pc - pb
    half = Z95 * math.sqrt((pb + pc - d * d) / m)
    return (c - b) / n, max(-1.0, d - half), min(1.0, d + half)


def min_detectable(n: int, discordant_rate: float, power: float = 0.8) -> float | None:
    """Connor's smallest detectable difference of paired rates at ALPHA (None: none)."""
    psi = discordant_rate
    za, zb = normal_quantile(1 - ALPHA / 2), normal_quantile(power)

    def needed(d: float) -> float:
        return (za * math.sqrt(psi) + zb * math.sqrt(max(0.0, psi - d * d))) ** 2 / (d * d)

    if n == 0 or psi <= 0 or needed(psi) > n:
        return None
    lo, hi = 0.0, psi
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if needed(mid) > n else (lo, mid)
    min_discordant = next(k for k in range(1, 65) if mcnemar_exact(0, k) < ALPHA)
    return max(hi, min_discordant / n)


def column(windows: list[dict], col: str) -> list[bool]:
    return [bool(w.get(col, False)) for w in windows]


def log_replay_failures(policy: dict) -> list[bool]:
    return [bool(w.get(AT_FAULT)) or bool(w.get("off_road")) for w in policy["log_replay"]]


def pair(a: list[bool], b: list[bool]) -> tuple[int, int]:
    """(windows failing under a only, under b only)."""
    return (sum(x and not y for x, y in zip(a, b)), sum(y and not x for x, y in zip(a, b)))


def pct(k: int, n: int) -> str:
    lo, hi = wilson(k, n)
    return f"{k} ({100 * k / n:.2f} %, {100 * lo:.2f}-{100 * hi:.2f})"


def load(path: Path) -> dict:
    doc = json.loads(path.read_text())
    (policy,) = doc["policies"]
    return policy


def window_keys(picks: Path) -> list[tuple[int, int]]:
    return [(p["scene"], p["start_frame"]) for p in json.loads(picks.read_text())["picks"]]


def load_parts(evals: Path, stem: str, keep: int) -> dict | None:
    """A policy's held-out evaluation and its top-up's, concatenated and cut to the first
    `keep` windows (None when the main part is missing). Categories are counted by the
    evaluation, not per window: they cover every window of the parts read (`categories_n`)."""
    main = evals / f"{stem}.json"
    if not main.exists():
        return None
    policy = load(main)
    topup = evals / "topup" / f"{stem}.json"
    parts = [policy] + ([load(topup)] if topup.exists() else [])
    merged = {k: sum((p[k] for p in parts), [])[:keep] for k in ("critical", "log_replay")}
    for k in ("critical_categories", "log_replay_categories"):
        merged[k] = {c: sum(p.get(k, {}).get(c, 0) for p in parts) for c in policy.get(k, {})}
    merged["categories_n"] = sum(len(p["critical"]) for p in parts)
    merged["parts"] = len(parts)
    return merged


def curve_summary(path: Path) -> str:
    rows = [line.split(",") for line in path.read_text().splitlines()[1:] if line]
    if not rows:
        return "empty"
    loss = [float(r[1]) for r in rows]
    crit = [float(r[4]) for r in rows if int(r[3]) > 0]
    k = max(1, len(loss) // 10)
    mean = lambda xs: sum(xs) / len(xs) if xs else float("nan")  # noqa: E731
    text = f"loss {mean(loss[:k]):.4f} -> {mean(loss[-k:]):.4f}"
    if crit:
        kc = max(1, len(crit) // 10)
        text += f"; critical states' loss {mean(crit[:kc]):.4f} -> {mean(crit[-kc:]):.4f}"
    return text


def main(out: Path, keep: int) -> None:
    evals = out / "evals"
    stems = [p.stem for p in sorted(evals.glob("*.json")) if p.stem != "expert"]
    policies = {s: load_parts(evals, s, keep) for s in stems}
    if "base" not in policies:
        sys.exit(f"no {evals / 'base.json'}")
    base = policies["base"]
    n = len(base["critical"])
    # Every policy's evaluation must cover the same windows as the base's.
    short = [k for k, p in policies.items() if len(p["critical"]) != n]
    for k in short:
        print(f"(left out: {k} covers {len(policies[k]['critical'])} windows, not {n})\n")
        del policies[k]
    commit = (out / "commit.txt").read_text().strip() if (out / "commit.txt").exists() else "?"
    print(f"# Held-out critical windows: {out}\n")
    print(f"{n} held-out critical windows (the base policy's critical picks on scenes never used "
          f"for training or augmentation: the first {keep} in scene then start order, of "
          f"{'the held-out and top-up scenes' if base['parts'] > 1 else 'the held-out scenes'}); "
          f"the first run's binary built from commit `{commit}` (every invocation: runs.txt).\n")
    keys = window_keys(out / "heldout-picks.json")
    if base["parts"] > 1 and (out / "heldout-topup-picks.json").exists():
        keys += window_keys(out / "heldout-topup-picks.json")
    keys = keys[:keep]

    # The floor and the base policy.
    print("## The floor and the base policy (critical windows; count, rate, Wilson 95 %)\n")
    cols = [AT_FAULT, "collision_front", "collision_rear", "collision_side", "off_road"]
    print("| policy | " + " | ".join(cols) + " |")
    print("|---|" + "---|" * len(cols))
    expert_path = evals / "expert.json"
    if expert_path.exists():
        flags = json.loads(expert_path.read_text()).get("flags", [])
        topup_path = evals / "topup" / "expert.json"
        if base["parts"] > 1 and topup_path.exists():
            flags += json.loads(topup_path.read_text()).get("flags", [])
        flags = flags[:keep]
        if len(flags) == n:
            cells = [pct(sum(column(flags, c)), n) for c in cols]
            print("| DRF ego (the expert) | " + " | ".join(cells) + " |")
    cells = [pct(sum(column(base["critical"], c)), n) for c in cols]
    print("| base policy | " + " | ".join(cells) + " |\n")

    # Arms against their control.
    name = re.compile(r"g(\d+)-(\w+)-s(\d+)$")
    runs = sorted(
        (int(m[1]), m[2], int(m[3]))
        for k in policies
        if (m := name.match(k))
    )
    print("## The goal: each arm against the control of its seed and generation\n")
    print("At fault: nuPlan's at-fault collisions on the critical windows (windows with one). "
          "Log-replay failures: at-fault collision or off-road on the log-replay windows. "
          f"Goal: arm < control with McNemar p < {ALPHA}, and the log-replay difference's upper "
          "95 % bound below +0.5 pp.\n")
    print("| gen | arm | seed | at fault control | at fault arm | only control / only arm "
          "| McNemar p | power: min. detectable | log-replay failures control / arm "
          "| difference (95 % CI) | goal |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    paper_rows = []
    for g, arm, seed in runs:
        if arm == "control":
            continue
        control = policies.get(f"g{g}-control-s{seed}")
        child = policies[f"g{g}-{arm}-s{seed}"]
        if control is None:
            continue
        a, b = column(control["critical"], AT_FAULT), column(child["critical"], AT_FAULT)
        oc, oa = pair(a, b)
        p = mcnemar_exact(oc, oa)
        mdd = min_detectable(n, (oc + oa) / n)
        la, lb = log_replay_failures(control), log_replay_failures(child)
        lc, larm = pair(la, lb)
        d, lo, hi = paired_difference(lc, larm, n)
        goal = sum(b) < sum(a) and p < ALPHA and hi < 0.005
        print(f"| {g} | {arm} | {seed} | {pct(sum(a), n)} | {pct(sum(b), n)} | {oc} / {oa} "
              f"| {p:.2g} | {'-' if mdd is None else f'{100 * mdd:.2f} pp'} "
              f"| {sum(la)} / {sum(lb)} | {100 * d:+.2f} pp ({100 * lo:+.2f}, {100 * hi:+.2f}) "
              f"| {'met' if goal else 'not met'} |")
        cells = []
        for col in PAPER:
            for setting in ("critical", "log_replay"):
                x, y = column(control[setting], col), column(child[setting], col)
                ox, oy = pair(x, y)
                cells.append(f"{sum(x)} / {sum(y)} (p {mcnemar_exact(ox, oy):.2g})")
        paper_rows.append((g, arm, seed, cells))

    print("\n## The paper's columns, control / arm (exact McNemar p)\n")
    header = [f"{c} {s}" for c in PAPER for s in ("critical", "log-replay")]
    print("| gen | arm | seed | " + " | ".join(header) + " |")
    print("|---|---|---|" + "---|" * len(header))
    for g, arm, seed, cells in paper_rows:
        print(f"| {g} | {arm} | {seed} | " + " | ".join(cells) + " |")

    print("\n## Every policy against the base policy (critical windows)\n")
    print("| policy | at fault | only base / only policy | McNemar p | front | rear | side "
          "| off-road |")
    print("|---|---|---|---|---|---|---|---|")
    base_af = column(base["critical"], AT_FAULT)
    for g, arm, seed in runs:
        key = f"g{g}-{arm}-s{seed}"
        pol = policies[key]
        af = column(pol["critical"], AT_FAULT)
        ob, op = pair(base_af, af)
        counts = [sum(column(pol["critical"], c)) for c in cols[1:]]
        print(f"| {key} | {sum(af)} | {ob} / {op} | {mcnemar_exact(ob, op):.2g} | "
              + " | ".join(map(str, counts)) + " |")

    own_section(out, evals, policies, keys, runs)

    print(f"\n## Collisions per nuPlan category (critical windows; counted over all "
          f"{base['categories_n']} evaluated windows, the top-up's past the first {keep} "
          "included)\n")
    cats = sorted(base.get("critical_categories", {}).keys())
    if cats:
        print("| policy | " + " | ".join(cats) + " |")
        print("|---|" + "---|" * len(cats))
        for key in ["base"] + [f"g{g}-{arm}-s{seed}" for g, arm, seed in runs]:
            c = policies[key].get("critical_categories", {})
            print(f"| {key} | " + " | ".join(str(c.get(k, "")) for k in cats) + " |")

    print("\n## Learning curves (mean of the first and last tenth of the iterations)\n")
    for g, arm, seed in runs:
        csv = out / f"g{g}" / f"{arm}-s{seed}.csv"
        if csv.exists():
            print(f"- g{g} {arm} s{seed}: {curve_summary(csv)}")

    for file, title in [("timings.txt", "Timings (wall seconds, 2 cores shared)"),
                        ("runs.txt", "Invocations (binary commit, knobs, load average)")]:
        if (out / file).exists():
            print(f"\n## {title}\n")
            print("```")
            print((out / file).read_text().rstrip())
            print("```")


def own_section(out: Path, evals: Path, policies: dict, keys: list, runs: list) -> None:
    """Each searched policy on its own critical picks of the kept held-out windows, beside the
    base policy's own (its critical picks are the held-out picks), and each arm against the
    control of its seed and generation, window by window."""
    kept = {k: i for i, k in enumerate(keys)}
    own = {}
    for path in sorted((evals / "own").glob("*.json")):
        name = path.stem
        picks = window_keys(out / "own" / f"{name}-picks.json")
        flags = load(path)["critical"]
        topup = evals / "own" / "topup" / f"{name}.json"
        if topup.exists():
            picks += window_keys(out / "own" / f"{name}-topup-picks.json")
            flags += load(topup)["critical"]
        own[name] = {k: f for k, f in zip(picks, flags) if k in kept}
    if not own:
        return
    # The windows every searched policy covers (the first OWN_SCENES scenes).
    common = sorted(set.intersection(*(set(o) for o in own.values())), key=kept.get)
    m = len(common)
    base = [policies["base"]["critical"][kept[k]] for k in common]
    print(f"\n## Own-critical: each policy's own critical search of {m} held-out windows\n")
    print("Each policy searched over the 2^M combinations of the same windows (its worst case: "
          "what a user searching it sees), evaluated on its own picks; the base policy's own "
          "picks are the held-out picks.\n")
    cols = [AT_FAULT, "collision_front", "collision_rear", "collision_side", "off_road"]
    print("| policy | " + " | ".join(cols) + " |")
    print("|---|" + "---|" * len(cols))
    print("| base policy | " + " | ".join(pct(sum(column(base, c)), m) for c in cols) + " |")
    for name in own:
        flags = [own[name][k] for k in common]
        print(f"| {name} | " + " | ".join(pct(sum(column(flags, c)), m) for c in cols) + " |")
    print("\n| gen | arm | seed | own at fault control / arm | only control / only arm "
          "| McNemar p | power: min. detectable |")
    print("|---|---|---|---|---|---|---|")
    for g, arm, seed in runs:
        a, b = own.get(f"g{g}-control-s{seed}"), own.get(f"g{g}-{arm}-s{seed}")
        if arm == "control" or a is None or b is None:
            continue
        x = column([a[k] for k in common], AT_FAULT)
        y = column([b[k] for k in common], AT_FAULT)
        oc, oa = pair(x, y)
        mdd = min_detectable(m, (oc + oa) / m)
        print(f"| {g} | {arm} | {seed} | {sum(x)} / {sum(y)} | {oc} / {oa} "
              f"| {mcnemar_exact(oc, oa):.2g} | {'-' if mdd is None else f'{100 * mdd:.2f} pp'} |")


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "out/generations"),
         int(sys.argv[2]) if len(sys.argv) > 2 else 5000)

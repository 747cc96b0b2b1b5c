#!/usr/bin/env python3
"""The table of a seed sweep (scripts/seeds.sh): each seed's final val metrics, the
mean, standard deviation and 95% Student-t interval over seeds, and the seeds that
collapsed (val SR below Random's on the same episodes, or a mean episode shorter than
3 steps). Also writes OUT/seeds.json.

Usage: scripts/seed_table.py OUT_DIR [NAME]
"""

import glob
import json
import math
import os
import statistics as st
import sys

# Two-sided 95% Student-t quantiles t_{0.975, df}, df = 1..30 (beyond: 1.96).
T975 = [12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228,
        2.201, 2.179, 2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086,
        2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042]
MIN_STEPS = 3.0


def last_json(path):
    lines = [l for l in open(path).read().splitlines() if l.strip()]
    return json.loads(lines[-1]) if lines else None


def interval(xs):
    """Mean, sample standard deviation and the 95% t half-width (0 for one seed)."""
    m = st.mean(xs)
    if len(xs) < 2:
        return m, 0.0, float("nan")
    sd = st.stdev(xs)
    t = T975[len(xs) - 2] if len(xs) - 1 <= len(T975) else 1.96
    return m, sd, t * sd / math.sqrt(len(xs))


def main():
    out = sys.argv[1]
    name = sys.argv[2] if len(sys.argv) > 2 else os.path.basename(out.rstrip("/"))
    rnd = last_json(f"{out}/random/eval.jsonl")
    rows = []
    for d in sorted(glob.glob(f"{out}/s*"), key=lambda p: int(p.rsplit("s", 1)[1]) if p.rsplit("s", 1)[1].isdigit() else 0):
        ev = f"{d}/final/eval.jsonl"
        if not os.path.exists(ev) or os.path.getsize(ev) == 0:
            continue
        e = last_json(ev)
        s = json.load(open(f"{d}/summary.json"))
        seed = os.path.basename(d)[1:]
        collapsed = (rnd is not None and e["sr"] < rnd["sr"]) or e["steps"] < MIN_STEPS
        rows.append({"seed": seed, "env_steps": s.get("env_steps"), "wall_s": s.get("wall_s"),
                     "sr": e["sr"], "spl": e["spl"], "sna": e["sna"], "dtg": e["dtg"],
                     "steps": e["steps"], "episodes": e["episodes"], "collapsed": collapsed})
    if not rows:
        print(f"seed_table: no scored runs in {out}", file=sys.stderr)
        sys.exit(1)
    print(f"## {name}: {len(rows)} seeds, final checkpoints on {rows[0]['episodes']} val episodes\n")
    print("| seed | env steps | wall (s) | val SR | val SPL | val SNA | DTG (m) | mean steps | collapsed |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        wall = f"{r['wall_s']:.0f}" if isinstance(r["wall_s"], (int, float)) else "-"
        print(f"| {r['seed']} | {r['env_steps']} | {wall} | {r['sr']:.3f} | {r['spl']:.3f} | {r['sna']:.3f} "
              f"| {r['dtg']:.2f} | {r['steps']:.1f} | {'yes' if r['collapsed'] else 'no'} |")
    if rnd is not None:
        print(f"| Random | - | - | {rnd['sr']:.3f} | {rnd['spl']:.3f} | {rnd['sna']:.3f} | {rnd['dtg']:.2f} "
              f"| {rnd['steps']:.1f} | - |")
    summary = {"name": name, "seeds": rows, "random": rnd}
    print()
    for key, label in [("sr", "val SR"), ("spl", "val SPL"), ("sna", "val SNA")]:
        m, sd, hw = interval([r[key] for r in rows])
        summary[key] = {"mean": m, "std": sd, "ci95": [m - hw, m + hw] if not math.isnan(hw) else None}
        ci = f"[{m - hw:.3f}, {m + hw:.3f}]" if not math.isnan(hw) else "- (one seed)"
        print(f"{label}: mean {m:.3f}, std {sd:.3f}, 95% t interval {ci}")
    n_coll = sum(r["collapsed"] for r in rows)
    summary["collapsed"] = n_coll
    twice = sum(r["sr"] >= 2 * rnd["sr"] for r in rows) if rnd is not None else None
    summary["at_least_twice_random"] = twice
    print(f"collapsed: {n_coll} of {len(rows)} (val SR below Random's {rnd['sr']:.3f} or mean episode < {MIN_STEPS:.0f} steps)"
          if rnd is not None else f"collapsed: {n_coll} of {len(rows)}")
    if twice is not None:
        print(f"val SR >= 2x Random ({2 * rnd['sr']:.3f}): {twice} of {len(rows)}")
    json.dump(summary, open(f"{out}/seeds.json", "w"), indent=1)


if __name__ == "__main__":
    main()

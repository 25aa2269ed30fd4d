"""Slices after injected flips, by kind, per arm (reads a study.json, or the
study's stacks.partial.jsonl): isolated flips, runs of two or more
consecutive flipped navigators, and a flip of navigator 0 (no pose known
yet). Also the obliqueness of every other slice of the stacks with flips,
against the same slices of the same stacks without injection when a second
file is given. Standard library only.

    python3 flip_breakdown.py flips-0.1/study.json [no-injection/study.json]
"""

import json
import statistics
import sys


def stacks(path):
    if path.endswith(".jsonl"):
        return [json.loads(line) for line in open(path)]
    return json.load(open(path))["stacks"]


def kind(k, flips):
    if k == 0:
        return "navigator 0"
    run = (k - 1 in flips) or (k + 1 in flips)
    return "in a run of 2+" if run else "isolated"


def fmt(v):
    if not v:
        return "–"
    return f"{statistics.mean(v):.1f} (median {statistics.median(v):.1f}, max {max(v):.1f}, n {len(v)})"


def main():
    flipped = stacks(sys.argv[1])
    clean = {s["index"]: s for s in stacks(sys.argv[2])} if len(sys.argv) > 2 else {}
    arms = [a["arm"] for a in flipped[0]["arms"]]
    kinds = ["isolated", "in a run of 2+", "navigator 0"]
    n_flips = {k: 0 for k in kinds}
    for s in flipped:
        f = set(s["injected_flips"])
        for k in f:
            n_flips[kind(k, f)] += 1
    print(f"{len(flipped)} stacks, {sum(len(s['injected_flips']) for s in flipped)} flips: "
          + ", ".join(f"{k} {v}" for k, v in n_flips.items()))
    print()
    print("| arm | flip kind | obliqueness ° of the flipped navigator's slice: mean (median, max, n) | statuses |")
    print("|---|---|---|---|")
    for i, arm in enumerate(arms):
        for kd in kinds:
            obl, st = [], {}
            for s in flipped:
                f = set(s["injected_flips"])
                for fs in s["arms"][i]["flipped_slices"]:
                    if kind(fs["index"], f) == kd:
                        if fs["obliqueness_deg"] is not None:
                            obl.append(fs["obliqueness_deg"])
                        st[fs["status"]] = st.get(fs["status"], 0) + 1
            print(f"| {arm} | {kd} | {fmt(obl)} | "
                  + (", ".join(f"{k} {v}" for k, v in sorted(st.items())) or "–") + " |")
    if clean:
        print()
        print("Slices after the flipped ones (k+1, k+2, not flipped themselves) and the same")
        print("slices without injection, obliqueness °:")
        print()
        print("| arm | with flips | without injection |")
        print("|---|---|---|")
        for i, arm in enumerate(arms):
            w, wo = [], []
            for s in flipped:
                c = clean.get(s["index"])
                if c is None:
                    continue
                ca = next((a for a in c["arms"] if a["arm"] == arm), None)
                if ca is None:
                    continue
                f = set(s["injected_flips"])
                after = {k + d for k in f for d in (1, 2)} - f
                for k in sorted(after):
                    if k < len(s["arms"][i]["slice_obliqueness_deg"]):
                        a = s["arms"][i]["slice_obliqueness_deg"][k]
                        b = ca["slice_obliqueness_deg"][k]
                        if a is not None and b is not None:
                            w.append(a)
                            wo.append(b)
            print(f"| {arm} | {fmt(w)} | {fmt(wo)} |")

        print()
        print("Per-stack change of mean obliqueness ° (with flips − without), by the")
        print("stack's flips: a flip of navigator 0 or two consecutive flips, or neither:")
        print()
        print("| arm | stacks | n | mean change | median change |")
        print("|---|---|---|---|---|")
        for arm in arms:
            for label, want in (("flip of navigator 0 or a run of 2+", True),
                                ("isolated flips only, or none", False)):
                d = []
                for s in flipped:
                    f = set(s["injected_flips"])
                    worst = 0 in f or any(k + 1 in f for k in f)
                    c = clean.get(s["index"])
                    if worst != want or c is None:
                        continue
                    a = next((x for x in s["arms"] if x["arm"] == arm), None)
                    b = next((x for x in c["arms"] if x["arm"] == arm), None)
                    if a and b and a["e3pose"]["obliqueness_deg"] is not None \
                            and b["e3pose"]["obliqueness_deg"] is not None:
                        d.append(a["e3pose"]["obliqueness_deg"] - b["e3pose"]["obliqueness_deg"])
                if d:
                    print(f"| {arm} | {label} | {len(d)} | {statistics.mean(d):.2f} | "
                          f"{statistics.median(d):.2f} |")


if __name__ == "__main__":
    main()

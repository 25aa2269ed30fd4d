"""The randomisation ablation's table (issue 26) from evaluate's per_volume.json:
mean, median, > 30 degrees and front/back flips per arm, and the paired Wilcoxon
signed-rank test of each arm against the full randomisation.

    python -m e3pose_train.ablation_table docs/generalisation/ablation-harmonic/per_volume.json
"""
import json
import sys

import numpy as np
from scipy.stats import wilcoxon

rows = json.load(open(sys.argv[1]))
names = ["default", "full400", "nocontrast400", "rigidneck400"]
err = {n: np.array([r.get(f"rot_err_deg[{n}]", np.nan) for r in rows], float) for n in names}
flip = {n: np.array([bool(r.get(f"flip[{n}]", False)) for r in rows]) for n in names}
ok = np.all([np.isfinite(err[n]) for n in names], axis=0)
print(f"navigators with a brain found (all arms): {ok.sum()} of {len(rows)}")
print("| arm | mean | median | > 30° | flips | vs full (better on / p) |")
print("|---|---|---|---|---|---|")
for n in names:
    e = err[n][ok]
    over, flips = (e > 30), flip[n][ok]
    line = (f"| {n} | {e.mean():.1f} | {np.median(e):.1f} | {over.sum()} ({100 * over.mean():.0f}%) "
            f"| {flips.sum()} ({100 * flips.mean():.1f}%) |")
    if n != "full400":
        f = err["full400"][ok]
        p = wilcoxon(e, f).pvalue
        line += f" {(e < f).sum()} of {ok.sum()}, p = {p:.2g} |"
    else:
        line += " — |"
    print(line)

"""Fit and check the per-navigator confidence of a bundle (``confidence.json``).

The Rust pipeline computes the confidence *signals* of every estimate
(``engine/src/confidence.rs``: the spread of rotated E3CNN views, the output
norms, the orthogonality residual, where the eyes are against where the pose
puts them, the brain volume). This module turns them into two calibrated
probabilities, P(rotation error > 30°) and P(> 15°), with logistic models, and
chooses the threshold the bundle ships with.

Fitting uses simulated navigators of the *training* family only, never a
held-out set:

    e3pose estimate --backend cpu --views 2 [--eye-stage STAGE] --format json --output CAL.json DATA/images
    python -m e3pose_train.confidence fit --views 2 \\
        --set DATA_A CAL_A.json --set DATA_B CAL_B.json --out BUNDLE/confidence.json

Checking runs once per model and family, on estimates made with the
calibrated bundle, whatever it says:

    e3pose estimate --backend cpu --model BUNDLE --format json --output EST.json TEST/images
    python -m e3pose_train.confidence report --set TEST EST.json --name own --out REPORT_DIR

``report`` writes ``NAME.json`` (AUROC, the counts at the shipped threshold,
the reliability table, and every navigator's error and probabilities) and
``NAME_reliability.png``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

import numpy as np

from .data import rotation_from_euler_xyz_deg

FORMAT = "e3pose-confidence/1"
FEATURES = [
    "view_spread_median_deg",
    "view_spread_max_deg",
    "log_norm_ex",
    "log_norm_ey",
    "log_norm_ez",
    "log_min_vector_norm",
    "orthogonality_residual",
    "eyes_found",
    "eye_direction_error_deg",
    "log_brain_volume_ml",
    "brain_axis_angle_deg",
    "brain_axis_angle_x_elongation",
    "log_brain_elongation",
]
HALF_TURN_Z = np.diag([-1.0, -1.0, 1.0])


def feature_value(signals: dict, name: str) -> float:
    """The Rust side's ``Signals::value`` (confidence.rs), written again."""
    log = lambda x: math.log(max(float(x), 1e-6))  # noqa: E731
    norms = signals["norms"]
    return {
        "view_spread_median_deg": lambda: float(signals["view_spread_median_deg"]),
        "view_spread_max_deg": lambda: float(signals["view_spread_max_deg"]),
        "log_norm_ex": lambda: log(norms[0]),
        "log_norm_ey": lambda: log(norms[1]),
        "log_norm_ez": lambda: log(norms[2]),
        "log_min_vector_norm": lambda: log(signals["min_vector_norm"]),
        "orthogonality_residual": lambda: float(signals["orthogonality_residual"]),
        "eyes_found": lambda: 1.0 if signals["eyes_found"] else 0.0,
        "eye_direction_error_deg": lambda: float(signals["eye_direction_error_deg"]),
        "log_brain_volume_ml": lambda: log(signals["brain_volume_ml"]),
        "brain_axis_angle_deg": lambda: float(signals["brain_axis_angle_deg"]),
        "brain_axis_angle_x_elongation": lambda: float(signals["brain_axis_angle_deg"])
        * (float(signals["brain_elongation"]) - 1.0),
        "log_brain_elongation": lambda: log(signals["brain_elongation"]),
    }[name]()


def features_of(signals: dict, source) -> list[float]:
    try:
        return [feature_value(signals, n) for n in FEATURES]
    except KeyError as e:
        raise ValueError(f"{source}: the estimates carry no signal {e} (made by an older e3pose?)") from None


def geodesic_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = (np.trace(a.T @ b) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, float(c)))))


def load_set(data: Path, estimates: Path) -> list[dict]:
    """Every navigator of ``data/poses.csv`` that the Rust run estimated: its
    rotation and translation errors, whether it is a front/back flip, its
    signals and (from a calibrated bundle) its probabilities."""
    with open(data / "poses.csv", newline="") as f:
        truth = {r["frame_id"]: r for r in csv.DictReader(f)}
    records = json.loads(estimates.read_text())
    out = []
    for rec in records:
        fid = Path(rec["file"]).name.split(".")[0]
        row = truth.get(fid)
        if row is None:
            raise ValueError(f"{estimates}: {fid} is not in {data / 'poses.csv'}")
        if rec.get("pose_voxel") is None or rec.get("confidence") is None:
            out.append({"frame_id": fid, "estimated": False, "status": rec["status"], "reason": rec["reason"]})
            continue
        pv = np.asarray(rec["pose_voxel"], dtype=float)
        spacing = np.linalg.norm(pv[:3, :3], axis=0)
        r_est = pv[:3, :3] / spacing
        r_true = rotation_from_euler_xyz_deg([row["rot_x"], row["rot_y"], row["rot_z"]])
        t_true = np.array([float(row[k]) for k in ("t_vox_i", "t_vox_j", "t_vox_k")])
        conf = rec["confidence"]
        p30, p15 = conf.get("p_error_over_30"), conf.get("p_error_over_15")
        out.append({
            "frame_id": fid,
            "estimated": True,
            "status": rec["status"],
            "reason": rec["reason"],
            "rotation_error_deg": geodesic_deg(r_est, r_true),
            "flip": geodesic_deg(r_est, r_true @ HALF_TURN_Z) < 30.0,
            "translation_error_mm": float(np.linalg.norm(pv[:3, 3] - t_true)) * float(row["voxel_mm"]),
            "features": features_of(conf["signals"], estimates),
            "views": int(conf["signals"]["views"]),
            "eye_stage": rec.get("eye_stage"),
            "p_error_over_30": None if p30 is None else float(p30),
            "p_error_over_15": None if p15 is None else float(p15),
        })
    return out


def fit_logistic(x: np.ndarray, y: np.ndarray, l2: float = 1.0, iters: int = 100) -> tuple[float, np.ndarray]:
    """L2-penalised logistic regression by Newton's method on standardised
    inputs (the intercept is not penalised). Returns (intercept, weights)."""
    n, d = x.shape
    a = np.hstack([np.ones((n, 1)), x])
    w = np.zeros(d + 1)
    pen = np.full(d + 1, l2)
    pen[0] = 0.0
    for _ in range(iters):
        p = 1.0 / (1.0 + np.exp(-(a @ w)))
        grad = a.T @ (p - y) + pen * w
        hess = (a * (p * (1 - p))[:, None]).T @ a + np.diag(pen)
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.abs(step).max() < 1e-10:
            break
    return float(w[0]), w[1:]


def auroc(score: np.ndarray, positive: np.ndarray) -> float:
    """Probability that a random positive scores above a random negative (ties half)."""
    pos, neg = score[positive], score[~positive]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    order = np.argsort(np.concatenate([pos, neg]), kind="mergesort")
    ranks = np.empty(len(order))
    allv = np.concatenate([pos, neg])[order]
    # average ranks over ties
    i = 0
    while i < len(allv):
        j = i
        while j + 1 < len(allv) and allv[j + 1] == allv[i]:
            j += 1
        ranks[order[i:j + 1]] = (i + j) / 2.0 + 1.0
        i = j + 1
    r_pos = ranks[: len(pos)].sum()
    return float((r_pos - len(pos) * (len(pos) + 1) / 2.0) / (len(pos) * len(neg)))


def model_json(names, mean, scale, intercept, weights) -> dict:
    return {"intercept": intercept, "terms": [
        {"feature": n, "mean": float(m), "scale": float(s), "weight": float(w)}
        for n, m, s, w in zip(names, mean, scale, weights, strict=True)]}


def predict(model: dict, x: np.ndarray) -> np.ndarray:
    z = np.full(len(x), model["intercept"])
    for i, t in enumerate(model["terms"]):
        z += t["weight"] * (x[:, i] - t["mean"]) / t["scale"]
    return 1.0 / (1.0 + np.exp(-z))


def choose_threshold(p30: np.ndarray, err: np.ndarray, max_false_flag: float) -> tuple[float, dict]:
    """The shipped threshold on P(error > 30°): the largest that flags every
    calibration navigator over 30°, unless that flags more than
    ``max_false_flag`` of those under 15°; then the smallest that keeps the
    false flags within it (safety first, within the operators' patience)."""
    miss, good = err > 30.0, err < 15.0
    catch_all = float(p30[miss].min()) - 1e-6 if miss.any() else 1.0
    false_at = lambda t: float((p30[good] > t).mean()) if good.any() else 0.0  # noqa: E731
    t = catch_all
    if false_at(t) > max_false_flag:
        t = float(np.quantile(p30[good], 1.0 - max_false_flag))
    t = min(max(t, 0.0), 1.0)
    return t, {"ok_over_30": int((miss & (p30 <= t)).sum()), "over_30": int(miss.sum()),
               "flagged_under_15": int((good & (p30 > t)).sum()), "under_15": int(good.sum())}


def eye_stage_of(rows: list[dict]):
    """The eye stage every estimate took its eyes from (None: the pose
    U-Net's own). The bundle must run the same one, so a mix is refused."""
    stages = {r.get("eye_stage") for r in rows}
    if len(stages) > 1:
        raise SystemExit(f"the estimates took their eyes from different eye stages: {sorted(map(str, stages))}")
    return stages.pop() if stages else None


def fit(args) -> None:
    rows = []
    for data, est in args.set:
        got = load_set(Path(data), Path(est))
        rows += [dict(r, set=Path(data).name) for r in got if r["estimated"]]
        print(f"{data}: {sum(r['estimated'] for r in got)} of {len(got)} estimated")
    views = {r["views"] for r in rows}
    if args.views > 0 and views != {args.views}:
        raise SystemExit(f"the estimates ran {sorted(views)} views, --views says {args.views}")
    eye_stage = eye_stage_of(rows)
    if args.views == 0:
        # No views in the bundle: the view signals cannot be used.
        args.without = sorted(set(args.without) | {"view_spread_median_deg", "view_spread_max_deg"})
    x = np.array([r["features"] for r in rows])
    err = np.array([r["rotation_error_deg"] for r in rows])
    # A signal that never varies on the calibration set (e.g. the eyes, for
    # a U-Net that never finds them) cannot be weighted: it is left out.
    used = [i for i in range(len(FEATURES)) if x[:, i].std() > 1e-9 and FEATURES[i] not in args.without]
    names = [FEATURES[i] for i in used]
    for i in sorted(set(range(len(FEATURES))) - set(used)):
        why = "asked" if FEATURES[i] in args.without else f"constant ({x[0, i]}) on the calibration set"
        print(f"left out {FEATURES[i]}: {why}")
    x = x[:, used]
    mean, scale = x.mean(0), x.std(0)
    xs = (x - mean) / scale
    models = {}
    for key, cut in (("miss_30", 30.0), ("miss_15", 15.0)):
        b, w = fit_logistic(xs, (err > cut).astype(float), l2=args.l2)
        models[key] = model_json(names, mean, scale, b, w)
        p = predict(models[key], x)
        print(f"{key}: {int((err > cut).sum())} of {len(err)} positive; calibration AUROC {auroc(p, err > cut):.3f}")
        for n, wi in sorted(zip(names, w, strict=True), key=lambda t: -abs(t[1])):
            print(f"    {n:26s} {wi:+.3f}")
    p30 = predict(models["miss_30"], x)
    t, counts = choose_threshold(p30, err, args.max_false_flag)
    print(f"threshold {t:.4f}: {counts}")
    out = {
        "format": FORMAT,
        "views": args.views,
        **({"eye_stage": eye_stage} if eye_stage is not None else {}),
        "miss_30": models["miss_30"],
        "miss_15": models["miss_15"],
        "max_miss_probability": t,
        "provenance": (f"fitted by e3pose_train.confidence on {len(rows)} simulated navigators of the "
                       f"training family ({', '.join(str(Path(d).name) for d, _ in args.set)}); "
                       f"signals {', '.join(names)}; L2 {args.l2}; threshold: every calibration error > 30° "
                       f"flagged unless that flags > {args.max_false_flag:.0%} of errors < 15°; at it {counts}"),
    }
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.out}")
    if args.table:
        with open(args.table, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["set", "frame_id", "rotation_error_deg", "flip", *FEATURES,
                        "p_error_over_30", "p_error_over_15"])
            p15 = predict(models["miss_15"], x)
            for r, a, b in zip(rows, p30, p15, strict=True):
                w.writerow([r["set"], r["frame_id"], f"{r['rotation_error_deg']:.3f}", int(r["flip"]),
                            *(f"{v:.6g}" for v in r["features"]), f"{a:.4f}", f"{b:.4f}"])
        print(f"wrote {args.table}")


def cross_validated_auroc(x: np.ndarray, y: np.ndarray, l2: float, seed: int, folds: int = 5) -> float:
    idx = np.random.default_rng(seed).permutation(len(x))
    p = np.zeros(len(x))
    for f in np.array_split(idx, folds):
        tr = np.setdiff1d(idx, f)
        m, sd = x[tr].mean(0), x[tr].std(0)
        sd[sd < 1e-9] = 1.0
        b, w = fit_logistic((x[tr] - m) / sd, y[tr], l2=l2)
        p[f] = 1.0 / (1.0 + np.exp(-(b + ((x[f] - m) / sd) @ w)))
    return auroc(p, y > 0.5)


def cv(args) -> None:
    """Choose signals on the calibration set itself: 5-fold cross-validated
    AUROC with and without the named signals, over several fold draws."""
    rows = []
    for data, est in args.set:
        rows += [r for r in load_set(Path(data), Path(est)) if r["estimated"]]
    x = np.array([r["features"] for r in rows])
    err = np.array([r["rotation_error_deg"] for r in rows])
    base = [i for i, n in enumerate(FEATURES)
            if n not in args.without and n not in args.candidate and x[:, i].std() > 1e-9]
    more = base + [FEATURES.index(n) for n in args.candidate]
    for cut in (30.0, 15.0):
        y = (err > cut).astype(float)
        a = [cross_validated_auroc(x[:, base], y, args.l2, s) for s in range(args.draws)]
        b = [cross_validated_auroc(x[:, more], y, args.l2, s) for s in range(args.draws)]
        print(f"error > {cut:.0f}°: without {', '.join(args.candidate)}: CV AUROC {np.mean(a):.4f} "
              f"({min(a):.4f}-{max(a):.4f}); with: {np.mean(b):.4f} ({min(b):.4f}-{max(b):.4f}); "
              f"{args.draws} draws of 5 folds, {len(rows)} navigators")


def reliability(p: np.ndarray, y: np.ndarray, bins: int = 10) -> list[dict]:
    edges = np.linspace(0.0, 1.0, bins + 1)
    out = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        sel = (p >= lo) & ((p < hi) if hi < 1.0 else (p <= hi))
        if sel.any():
            out.append({"lo": float(lo), "hi": float(hi), "n": int(sel.sum()),
                        "mean_predicted": float(p[sel].mean()), "observed": float(y[sel].mean())})
    return out


def report(args) -> None:
    (data, est), = args.set
    got = load_set(Path(data), Path(est))
    rows = [r for r in got if r["estimated"]]
    if any(r["p_error_over_30"] is None for r in rows):
        raise SystemExit(f"{est}: estimates carry no probabilities (was the bundle calibrated?)")
    err = np.array([r["rotation_error_deg"] for r in rows])
    p30 = np.array([r["p_error_over_30"] for r in rows])
    p15 = np.array([r["p_error_over_15"] for r in rows])
    status = np.array([r["status"] for r in rows])
    ok = status == "OK"
    miss, good = err > 30.0, err < 15.0
    flips = np.array([r["flip"] for r in rows])
    summary = {
        "name": args.name, "data": Path(data).name, "navigators": len(got), "estimated": len(rows),
        "rotation_error_mean_deg": float(err.mean()), "rotation_error_median_deg": float(np.median(err)),
        "over_30": int(miss.sum()), "over_15": int((err > 15).sum()), "under_15": int(good.sum()),
        "flips": int(flips.sum()),
        "auroc_30": auroc(p30, miss), "auroc_15": auroc(p15, err > 15.0),
        "ok_over_30": int((ok & miss).sum()), "ok_flips": int((ok & flips).sum()),
        "flagged_under_15": int((~ok & good).sum()),
        "flagged_under_15_fraction": float((~ok & good).sum() / max(1, good.sum())),
        "ok": int(ok.sum()),
        "ok_error_mean_deg": float(err[ok].mean()) if ok.any() else float("nan"),
        "ok_error_median_deg": float(np.median(err[ok])) if ok.any() else float("nan"),
        "brier_30": float(((p30 - miss) ** 2).mean()),
        "reliability_30": reliability(p30, miss.astype(float)),
        "reliability_15": reliability(p15, (err > 15.0).astype(float)),
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{args.name}.json").write_text(json.dumps(
        {"summary": summary, "per_navigator": [{k: v for k, v in r.items() if k != "features"} for r in got]},
        indent=1) + "\n")
    for k in ("auroc_30", "auroc_15", "ok_over_30", "ok_flips", "flagged_under_15", "flagged_under_15_fraction",
              "over_30", "flips", "ok", "ok_error_mean_deg", "ok_error_median_deg"):
        print(f"{args.name}: {k} = {summary[k]}")
    figure(summary, p30, p15, err, ok, out / f"{args.name}_reliability.png", args.name)


def figure(summary, p30, p15, err, ok, path: Path, name: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6))
    ax = axes[0]
    ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--", label="perfect calibration")
    for key, colour, label in (("reliability_30", "C3", "error > 30°"), ("reliability_15", "C0", "error > 15°")):
        b = summary[key]
        ax.plot([r["mean_predicted"] for r in b], [r["observed"] for r in b], "o-", color=colour,
                label=f"P({label})")
        for r in b:
            ax.annotate(str(r["n"]), (r["mean_predicted"], r["observed"]), fontsize=7,
                        textcoords="offset points", xytext=(3, -9), color=colour)
    ax.set_xlabel("predicted probability (bin mean)")
    ax.set_ylabel("observed frequency")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_title(f"{name}: reliability (navigators per bin beside each point)")
    ax.legend(loc="upper left", fontsize=8)
    ax = axes[1]
    ax.scatter(err[ok], p30[ok], s=10, color="C2", label=f"sent OK ({int(ok.sum())})")
    ax.scatter(err[~ok], p30[~ok], s=10, color="C3", marker="x", label=f"flagged ({int((~ok).sum())})")
    ax.axvline(30, color="0.5", lw=1, ls=":")
    ax.axvline(15, color="0.7", lw=1, ls=":")
    ax.set_xlabel("rotation error (degrees)")
    ax.set_ylabel("P(error > 30°)")
    ax.set_xlim(0, 180)
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"AUROC {summary['auroc_30']:.3f} (> 30°), {summary['auroc_15']:.3f} (> 15°); "
                 f"OK over 30°: {summary['ok_over_30']}")
    ax.legend(loc="center right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    print(f"wrote {path}")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("fit", help="fit confidence.json on training-family navigators")
    f.add_argument("--set", nargs=2, action="append", required=True, metavar=("DATA", "ESTIMATES_JSON"))
    f.add_argument("--views", type=int, required=True,
                   help="views the bundle runs (0: none; the view signals are then left out)")
    f.add_argument("--without", default=[], type=lambda t: t.split(","), help="signals to leave out")
    f.add_argument("--l2", type=float, default=1.0)
    f.add_argument("--max-false-flag", type=float, default=0.10)
    f.add_argument("--out", required=True, type=Path)
    f.add_argument("--table", type=Path, help="also write every calibration navigator's signals, error and fit (CSV)")
    c = sub.add_parser("cv", help="cross-validated AUROC with and without candidate signals")
    c.add_argument("--set", nargs=2, action="append", required=True, metavar=("DATA", "ESTIMATES_JSON"))
    c.add_argument("--candidate", required=True, type=lambda t: t.split(","))
    c.add_argument("--without", default=[], type=lambda t: t.split(","), help="signals left out of both")
    c.add_argument("--l2", type=float, default=1.0)
    c.add_argument("--draws", type=int, default=5)
    r = sub.add_parser("report", help="check a calibrated bundle's estimates on one set")
    r.add_argument("--set", nargs=2, action="append", required=True, metavar=("DATA", "ESTIMATES_JSON"))
    r.add_argument("--name", required=True)
    r.add_argument("--out", required=True, type=Path)
    args = ap.parse_args(argv)
    if args.cmd == "report" and len(args.set) != 1:
        raise SystemExit("report takes one --set")
    {"fit": fit, "report": report, "cv": cv}[args.cmd](args)


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""The CPU engine against PyTorch + e3nn on the same weights, interleaved.

Each alternation runs, back to back: the Rust bench (`cargo bench -p
e3pose-kernels --bench e3pose`, every bundle, GEMM probes included), then
`train/bench_torch.py` on every bundle (U-Net forward and the e3nn E3CNN with
its kernels built once, the fair baseline), then optionally the whole Rust
pipeline (`e3pose bench` on a navigator). A slow minute on a shared machine
thus hits every contender alike. Minima are over all rounds, medians over the
per-alternation medians.

    python kernels/scripts/export_bench_bundles.py /tmp/bench-bundles
    python kernels/scripts/bench_cpu_vs_torch.py --bundles /tmp/bench-bundles/light /tmp/bench-bundles/paper \
        --navigator docs/examples/navigator-ga30-6mm.nii.gz --pipeline-model models/default

Run from the repository root with the venv that has torch and e3nn.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
RUST_LINE = re.compile(r"^(?P<name>.+?)\s+min\s+(?P<min>[\d.]+) ms\s+median\s+(?P<med>[\d.]+) ms\s+(?P<gf>[\d.]+) GFLOP/s")


def progress(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3]) if Path("/proc/loadavg").exists() else "?"


def rust_round(bundles: list[str], rounds: int) -> dict[str, tuple[float, float, float]]:
    out = subprocess.run(
        ["cargo", "bench", "-q", "-p", "e3pose-kernels", "--bench", "e3pose", "--", "--rounds", str(rounds), *bundles],
        cwd=ROOT, check=True, capture_output=True, text=True,
    ).stdout
    series = {}
    for line in out.splitlines():
        m = RUST_LINE.match(line.strip())
        if m:
            series[m["name"].strip()] = (float(m["min"]), float(m["med"]), float(m["gf"]))
    return series


def torch_round(bundle: str, reps: int, python: str, variants: tuple[str, ...]) -> dict[str, tuple[float, float]]:
    with tempfile.NamedTemporaryFile(suffix=".json") as f:
        subprocess.run(
            [python, "bench_torch.py", "--bundle", bundle, "--variants", ",".join(variants), "--reps", str(reps),
             "--json", f.name],
            cwd=ROOT / "train", check=True, capture_output=True, text=True,
        )
        res = json.loads(Path(f.name).read_text())
    timings = res["results"]
    series = {}
    for name in variants:
        t = timings.get(name)
        if isinstance(t, dict) and "times_s" in t:
            ts = t["times_s"]
            series[name] = (min(ts) * 1e3, statistics.median(ts) * 1e3)
        elif isinstance(t, dict):
            series[name] = (t["min_s"] * 1e3, t["median_s"] * 1e3)
    return series


def pipeline_round(model: str, navigator: str, reps: int) -> dict[str, tuple[float, float]]:
    out = subprocess.run(
        ["cargo", "run", "-q", "--release", "-p", "e3pose-server", "--", "bench", "--backend", "cpu",
         "--model", model, "--reps", str(reps), navigator],
        cwd=ROOT, check=True, capture_output=True, text=True,
    ).stdout
    report = json.loads(out.strip().splitlines()[-1])
    return {s["stage"]: (s["min_ms"], s["median_ms"]) for s in report["stages"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundles", nargs="+", required=True)
    ap.add_argument("--alternations", type=int, default=3)
    ap.add_argument("--rust-rounds", type=int, default=3)
    ap.add_argument("--torch-reps", type=int, default=3)
    ap.add_argument("--navigator", help="NIfTI navigator for the whole-pipeline bench")
    ap.add_argument("--pipeline-model", default="models/default")
    ap.add_argument("--pipeline-reps", type=int, default=10)
    ap.add_argument("--python", default=sys.executable)
    ap.add_argument("--json", help="write every sample here")
    ap.add_argument("--eager", action="store_true",
                    help="also time eager e3nn (kernels rebuilt every call), the unfair second baseline")
    args = ap.parse_args()
    variants = ("unet", "e3_cached", "e3_eager") if args.eager else ("unet", "e3_cached")

    names = {b: Path(b).name for b in args.bundles}
    rust: dict[str, list] = {}
    torch: dict[str, list] = {}
    pipe: dict[str, list] = {}
    loads = []
    for alt in range(1, args.alternations + 1):
        loads.append(load())
        progress(f"alternation {alt}/{args.alternations}: rust (load {loads[-1]})")
        for k, v in rust_round(args.bundles, args.rust_rounds).items():
            rust.setdefault(k, []).append(v)
        for b in args.bundles:
            progress(f"alternation {alt}/{args.alternations}: torch {names[b]}")
            for k, v in torch_round(b, args.torch_reps, args.python, variants).items():
                torch.setdefault(f"{names[b]} {k}", []).append(v)
        if args.navigator:
            progress(f"alternation {alt}/{args.alternations}: pipeline")
            for k, v in pipeline_round(args.pipeline_model, args.navigator, args.pipeline_reps).items():
                pipe.setdefault(k, []).append(v)

    def agg(samples):
        return min(s[0] for s in samples), statistics.median(s[1] for s in samples)

    print(f"load averages at each alternation: {loads}")
    print("\n| series | min ms | median ms |\n|---|---|---|")
    for k, v in rust.items():
        mn, md = agg(v)
        print(f"| rust: {k} | {mn:.1f} | {md:.1f} |")
    for k, v in torch.items():
        mn, md = agg(v)
        print(f"| torch: {k} | {mn:.1f} | {md:.1f} |")
    print("\n| network | Rust min / median | PyTorch min / median | speed-up (median) |\n|---|---|---|---|")
    for b in args.bundles:
        n = names[b]
        model_id = json.loads((Path(b) / "manifest.json").read_text())["model_id"]
        for rust_key, torch_key, label in (("E3CNN", "e3_cached", "E3CNN (cached kernels)"),
                                           ("E3CNN", "e3_eager", "E3CNN (eager e3nn)"), ("U-Net", "unet", "U-Net")):
            rk = next((k for k in rust if k.startswith(model_id + " ") and rust_key in k and "+" not in k), None)
            tk = f"{n} {torch_key}"
            if rk is None or tk not in torch:
                continue
            (rmin, rmed), (tmin, tmed) = agg(rust[rk]), agg(torch[tk])
            print(f"| {n} {label} | {rmin:.1f} / {rmed:.1f} | {tmin:.1f} / {tmed:.1f} | {tmed / rmed:.2f}x |")
    if pipe:
        print("\n| pipeline stage | min ms | median ms |\n|---|---|---|")
        for k, v in pipe.items():
            mn, md = agg(v)
            print(f"| {k} | {mn:.1f} | {md:.1f} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"loads": loads, "rust": rust, "torch": torch, "pipeline": pipe}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

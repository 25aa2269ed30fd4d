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

`--isa avx2` caps both sides to AVX2 on a machine with AVX-512, the laptop
case: `E3POSE_CPU_ISA=avx2` for the Rust engine, `ATEN_CPU_CAPABILITY=avx2`
and `ONEDNN_MAX_CPU_ISA=AVX2` for PyTorch (the capability PyTorch then
reports is recorded). Each network's issued multiply-adds are read from the
Rust bench's header, so the report also gives its GFLOP/s on issued work as a
fraction of the sgemm probe's in the same round.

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
HEADER = re.compile(
    r"^(?P<bundle>\S+): .*U-Net \[[\d, ]+\] (?P<unet>[\d.]+) GMAC; E3CNN \S+ (?P<e3>[\d.]+) GMAC issued"
)
PROBE = "probe: matrixmultiply sgemm 1024^3"
RUST_LINE = re.compile(
    r"^(?P<name>.+?)\s+min\s+(?P<min>[\d.]+) ms\s+median\s+(?P<med>[\d.]+) ms\s+(?P<gf>[\d.]+) GFLOP/s"
)


def progress(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3]) if Path("/proc/loadavg").exists() else "?"


def isa_env(isa: str) -> dict[str, str]:
    """The environment that caps both engines to `isa` ("native": no cap)."""
    env = dict(os.environ)
    if isa == "avx2":
        env.update(E3POSE_CPU_ISA="avx2", ATEN_CPU_CAPABILITY="avx2", ONEDNN_MAX_CPU_ISA="AVX2")
    return env


def rust_round(bundles: list[str], rounds: int, env: dict[str, str],
               issued: dict[str, float]) -> dict[str, tuple[float, float, float]]:
    """One Rust bench round; fills `issued` (series name -> issued GFLOP) from the headers."""
    out = subprocess.run(
        ["cargo", "bench", "-q", "-p", "e3pose-kernels", "--bench", "e3pose", "--", "--rounds", str(rounds), *bundles],
        cwd=ROOT, check=True, capture_output=True, text=True, env=env,
    ).stdout
    series = {}
    for line in out.splitlines():
        h = HEADER.match(line.strip())
        if h:
            issued[f"{h['bundle']} U-Net"] = 2 * float(h["unet"])
            issued[f"{h['bundle']} E3CNN"] = 2 * float(h["e3"])
        m = RUST_LINE.match(line.strip())
        if m:
            series[m["name"].strip()] = (float(m["min"]), float(m["med"]), float(m["gf"]))
    return series


def torch_capability(python: str, env: dict[str, str]) -> str:
    return subprocess.run(
        [python, "-c", "import torch; print(torch.backends.cpu.get_cpu_capability())"],
        check=True, capture_output=True, text=True, env=env,
    ).stdout.strip()


def torch_round(bundle: str, reps: int, python: str, variants: tuple[str, ...],
                env: dict[str, str]) -> dict[str, tuple[float, float]]:
    with tempfile.NamedTemporaryFile(suffix=".json") as f:
        subprocess.run(
            [python, "bench_torch.py", "--bundle", bundle, "--variants", ",".join(variants), "--reps", str(reps),
             "--json", f.name],
            cwd=ROOT / "train", check=True, capture_output=True, text=True, env=env,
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


def pipeline_round(model: str, navigator: str, reps: int, env: dict[str, str]) -> dict[str, tuple[float, float]]:
    out = subprocess.run(
        ["cargo", "run", "-q", "--release", "-p", "e3pose-server", "--", "bench", "--backend", "cpu",
         "--model", model, "--reps", str(reps), navigator],
        cwd=ROOT, check=True, capture_output=True, text=True, env=env,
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
    ap.add_argument("--isa", choices=("native", "avx2"), default="native",
                    help="cap both engines to AVX2 (a laptop without AVX-512)")
    args = ap.parse_args()
    env = isa_env(args.isa)
    capability = torch_capability(args.python, env)
    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), "?") if Path("/proc/cpuinfo").exists() else "?"
    progress(f"cpu {cpu}; isa {args.isa}; PyTorch capability {capability}")
    issued: dict[str, float] = {}
    variants = ("unet", "e3_cached", "e3_eager") if args.eager else ("unet", "e3_cached")

    names = {b: Path(b).name for b in args.bundles}
    rust: dict[str, list] = {}
    torch: dict[str, list] = {}
    pipe: dict[str, list] = {}
    loads = []
    for alt in range(1, args.alternations + 1):
        loads.append(load())
        progress(f"alternation {alt}/{args.alternations}: rust (load {loads[-1]})")
        for k, v in rust_round(args.bundles, args.rust_rounds, env, issued).items():
            rust.setdefault(k, []).append(v)
        for b in args.bundles:
            progress(f"alternation {alt}/{args.alternations}: torch {names[b]}")
            for k, v in torch_round(b, args.torch_reps, args.python, variants, env).items():
                torch.setdefault(f"{names[b]} {k}", []).append(v)
        if args.navigator:
            progress(f"alternation {alt}/{args.alternations}: pipeline")
            for k, v in pipeline_round(args.pipeline_model, args.navigator, args.pipeline_reps, env).items():
                pipe.setdefault(k, []).append(v)

    def agg(samples):
        return min(s[0] for s in samples), statistics.median(s[1] for s in samples)

    print(f"cpu {cpu}; isa {args.isa}; PyTorch capability {capability}")
    print(f"load averages at each alternation: {loads}")
    print("\n| series | min ms | median ms |\n|---|---|---|")
    for k, v in rust.items():
        mn, md = agg(v)
        print(f"| rust: {k} | {mn:.1f} | {md:.1f} |")
    for k, v in torch.items():
        mn, md = agg(v)
        print(f"| torch: {k} | {mn:.1f} | {md:.1f} |")
    print("\n| network | Rust min / median | PyTorch min / median | speed-up, median (min) |\n|---|---|---|---|")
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
            print(f"| {n} {label} | {rmin:.1f} / {rmed:.1f} | {tmin:.1f} / {tmed:.1f} | "
                  f"{tmed / rmed:.2f}x ({tmin / rmin:.2f}x) |")
    probe = rust.get(PROBE)
    efficiency = {}
    if probe:
        probe_gf = statistics.median(s[2] for s in probe)
        print(f"\nsgemm probe: {probe_gf:.1f} GFLOP/s (median of the rounds' medians)")
        print("\n| network | issued GFLOP | GFLOP/s on issued work (median) | of the sgemm probe |\n|---|---|---|---|")
        for name, gflop in issued.items():
            rk = next((k for k in rust if k.startswith(name)), None)
            if rk is None:
                continue
            gfs = gflop / (agg(rust[rk])[1] / 1e3)
            efficiency[name] = {"issued_gflop": gflop, "gflops": gfs, "of_probe": gfs / probe_gf}
            print(f"| {name} | {gflop:.2f} | {gfs:.1f} | {100 * gfs / probe_gf:.0f}% |")
    if pipe:
        print("\n| pipeline stage | min ms | median ms |\n|---|---|---|")
        for k, v in pipe.items():
            mn, md = agg(v)
            print(f"| {k} | {mn:.1f} | {md:.1f} |")
    if args.json:
        Path(args.json).write_text(json.dumps({
            "cpu": cpu, "isa": args.isa, "torch_capability": capability, "loads": loads, "rust": rust,
            "torch": torch, "pipeline": pipe, "efficiency": efficiency}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

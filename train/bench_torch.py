#!/usr/bin/env python3
"""PyTorch baseline timings for the e3pose networks.

Variants (timed in interleaved rounds: each round runs every variant once):

* ``unet``        the PyTorch U-Net forward (logits + softmax), eval mode;
* ``unet_bundle`` the U-Net run from bundle tensors by the spec interpreter;
* ``e3_eager``    the e3nn E3CNN as trained: kernels rebuilt from the radial
                  weights through ``tp.right`` on every call;
* ``e3_cached``   the same model with kernels built once (``cache_kernels``);
* ``e3_bundle``   the dense bundle tensors run by the spec interpreter
                  (``e3pose_train.reference``): plain ``conv3d`` on the exact
                  weights the Rust engine loads.

Usage (from ``train/``)::

    python bench_torch.py --config light --reps 5
    python bench_torch.py --config paper --reps 1 --warmup 0 --variants e3_eager,e3_cached
    python bench_torch.py --bundle fixtures/golden/tiny --reps 5 --json out.json
    python bench_torch.py --bundle /tmp/bench-bundles/paper --device cuda --variants unet,e3_cached

``--device cuda`` runs every variant on the GPU (timings wait for the
device with ``torch.cuda.synchronize``).

With ``--bundle`` the weights come from the bundle (``weights.safetensors``
for the ``*_bundle`` variants, ``torch_state.safetensors`` for the PyTorch
ones) and the config from its manifest; otherwise random weights of the
chosen preset. As a library: ``bench_torch.run(...)`` returns the same dict
that ``--json`` writes.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch  # noqa: E402

from e3pose_train import reference  # noqa: E402
from e3pose_train.bundle import (  # noqa: E402
    TORCH_STATE,
    _e3cnn_ops_and_weights,
    _unet_ops_and_weights,
    load_bundle,
    load_torch_models,
)
from e3pose_train.e3cnn import E3CNN, E3CNNConfig  # noqa: E402
from e3pose_train.unet import UNet, UNetConfig  # noqa: E402

ALL_VARIANTS = ("unet", "unet_bundle", "e3_eager", "e3_cached", "e3_bundle")
DEFAULT_VARIANTS = ("unet", "e3_eager", "e3_cached", "e3_bundle")


def e3cnn_dense_macs(e3: E3CNN) -> int:
    """Multiply-accumulates of the dense convolutions (5^3 taps + self-connection)."""
    g = e3.config.input_grid
    macs = 0
    for n, blk in enumerate(e3.blocks):
        vox = (g[0] >> n) * (g[1] >> n) * (g[2] >> n)
        for c in (blk.conv1, blk.conv2) + ((e3.out,) if n == len(e3.blocks) - 1 else ()):
            macs += c.irreps_out.dim * c.irreps_in.dim * (c.kernel_size**3 + 1) * vox
    return macs


def _models(config: str, unet_grid: int | None, seed: int):
    torch.manual_seed(seed)
    if config == "paper":
        ucfg, ecfg = UNetConfig.paper(unet_grid or 128), E3CNNConfig.paper()
    elif config == "light":
        ucfg, ecfg = UNetConfig.light(unet_grid or 128), E3CNNConfig.light()
    elif config == "tiny":
        ucfg, ecfg = UNetConfig.tiny(unet_grid or 16), E3CNNConfig.tiny()
    else:
        raise ValueError(f"unknown config {config!r}")
    return UNet(ucfg).eval(), E3CNN(ecfg).eval()


def run(config: str = "light", bundle: str | None = None, variants=DEFAULT_VARIANTS, reps: int = 5,
        warmup: int = 1, threads: int | None = None, unet_grid: int | None = None, seed: int = 0,
        log=print, device: str = "cpu") -> dict:
    """Time the variants; returns {"meta": ..., "results": {variant: {...}}} with seconds."""
    variants = tuple(variants)
    bad = set(variants) - set(ALL_VARIANTS)
    if bad:
        raise ValueError(f"unknown variants {sorted(bad)}; choose from {ALL_VARIANTS}")
    if threads:
        torch.set_num_threads(threads)
    t0 = time.perf_counter()
    if bundle:
        manifest, W = load_bundle(bundle)
        if not (Path(bundle) / TORCH_STATE).exists():
            raise ValueError(f"{bundle} has no {TORCH_STATE}: the PyTorch variants cannot be rebuilt from "
                             "dense kernels alone (export with include_torch_state=True)")
        unet, e3 = load_torch_models(bundle)
        config = f"bundle:{manifest['model_id']}"
    else:
        unet, e3 = _models(config, unet_grid, seed)
        manifest, W = {}, {}
        if "unet_bundle" in variants:
            sec, w = _unet_ops_and_weights(unet)
            manifest["unet"], W = sec, {**W, **w}
        if "e3_bundle" in variants:
            sec, w = _e3cnn_ops_and_weights(e3)
            manifest["e3cnn"], W = sec, {**W, **w}
    if "e3cnn" in manifest:
        # compact (version-2) kernels: assemble the dense ones once, as the Rust loader does
        manifest, W = reference.with_dense_kernels(manifest, W)
    dev = torch.device(device)
    unet, e3 = unet.to(dev), e3.to(dev)
    W = {k: (v.to(dev) if isinstance(v, torch.Tensor) else v) for k, v in W.items()}
    setup_s = time.perf_counter() - t0

    g = torch.Generator().manual_seed(seed + 1)
    xu = torch.rand(1, 1, *unet.config.input_grid, generator=g).to(dev)
    xe = torch.rand(1, 1, *e3.config.input_grid, generator=g).to(dev)
    # GPU kernels run asynchronously: a timing must wait for them.
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)

    e3c = None
    cache_s = None
    if "e3_cached" in variants:
        # a second instance so that e3_eager stays eager in the interleaved loop
        e3c = E3CNN(e3.config).eval()
        e3c.load_state_dict(e3.state_dict())
        e3c = e3c.to(dev)
        t = time.perf_counter()
        e3c.cache_kernels()
        sync()
        cache_s = time.perf_counter() - t

    fns = {
        "unet": lambda: torch.softmax(unet(xu), dim=1),
        "unet_bundle": lambda: reference.run_unet(manifest, W, xu)["probs"],
        "e3_eager": lambda: e3(xe),
        "e3_cached": lambda: e3c(xe),
        "e3_bundle": lambda: reference.run_e3cnn(manifest, W, xe)["vectors"],
    }
    times = {v: [] for v in variants}
    outputs = {}
    with torch.inference_mode():
        for r in range(warmup + reps):
            for v in variants:
                t = time.perf_counter()
                out = fns[v]()
                sync()
                dt = time.perf_counter() - t
                if r >= warmup:
                    times[v].append(dt)
                outputs[v] = out
            if r >= warmup:
                log(f"round {r - warmup + 1}/{reps}: " + "  ".join(f"{v} {times[v][-1]:.3f}s" for v in variants))

    # the variants must agree (same weights), else the timing compares different things
    agree = {}
    if "e3_eager" in outputs:
        ref_out = outputs["e3_eager"]
        for v in ("e3_cached", "e3_bundle"):
            if v in outputs:
                agree[v] = float((outputs[v] - ref_out).abs().max() / ref_out.abs().max())
    if "unet" in outputs and "unet_bundle" in outputs:
        agree["unet_bundle"] = float((outputs["unet_bundle"] - outputs["unet"]).abs().max())

    results = {v: {"min_s": min(ts), "median_s": statistics.median(ts), "times_s": ts} for v, ts in times.items()}
    meta = {
        "config": config,
        "unet_grid": list(unet.config.input_grid),
        "unet_features": list(unet.config.features),
        "e3cnn_grid": list(e3.config.input_grid),
        "e3cnn_hidden": list(e3.config.hidden),
        "e3cnn_dense_gmac": e3cnn_dense_macs(e3) / 1e9,
        "reps": reps, "warmup": warmup, "threads": torch.get_num_threads(),
        "torch": torch.__version__, "e3nn": __import__("e3nn").__version__,
        "machine": platform.processor() or platform.machine(),
        "device": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu",
        "setup_s": setup_s, "kernel_cache_build_s": cache_s,
        "max_rel_diff_vs_e3_eager": agree,
    }
    return {"meta": meta, "results": results}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="light", choices=["tiny", "light", "paper"])
    ap.add_argument("--bundle", help="bundle directory (weights and config from it)")
    ap.add_argument("--variants", default=",".join(DEFAULT_VARIANTS),
                    help=f"comma list from {','.join(ALL_VARIANTS)}")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--unet-grid", type=int, default=None, help="U-Net cubic input size (default 128, tiny 16)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="write results to this file")
    ap.add_argument("--device", default="cpu", help="torch device: cpu (default) or cuda")
    a = ap.parse_args(argv)
    res = run(config=a.config, bundle=a.bundle, variants=[v for v in a.variants.split(",") if v], reps=a.reps,
              warmup=a.warmup, threads=a.threads, unet_grid=a.unet_grid, seed=a.seed, device=a.device)
    m = res["meta"]
    print(f"config {m['config']}: U-Net {m['unet_features']} on {m['unet_grid']}, E3CNN on {m['e3cnn_grid']} "
          f"({m['e3cnn_dense_gmac']:.1f} dense GMAC), {m['threads']} threads, torch {m['torch']}, e3nn {m['e3nn']}, "
          f"device {m['device']}")
    if m["kernel_cache_build_s"] is not None:
        print(f"kernel cache build: {m['kernel_cache_build_s']:.3f}s")
    for v, r in res["results"].items():
        print(f"{v:12s} min {r['min_s']:.4f}s  median {r['median_s']:.4f}s  (n={len(r['times_s'])})")
    print("max rel. diff vs e3_eager / unet:", {k: f"{x:.1e}" for k, x in m["max_rel_diff_vs_e3_eager"].items()})
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

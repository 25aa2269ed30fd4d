"""The baseline bench is callable as a library and compares like with like."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import bench_torch  # noqa: E402

GOLDEN = Path(__file__).resolve().parents[1] / "fixtures" / "golden" / "tiny"


def test_bench_runs_on_a_bundle_and_variants_agree():
    res = bench_torch.run(bundle=str(GOLDEN), variants=bench_torch.ALL_VARIANTS, reps=2, warmup=0,
                          log=lambda *a: None)
    assert set(res["results"]) == set(bench_torch.ALL_VARIANTS)
    for r in res["results"].values():
        assert len(r["times_s"]) == 2 and 0 < r["min_s"] <= r["median_s"]
    agree = res["meta"]["max_rel_diff_vs_e3_eager"]
    assert agree["e3_cached"] < 1e-5 and agree["e3_bundle"] < 1e-5 and agree["unet_bundle"] < 1e-5
    assert res["meta"]["config"] == "bundle:golden-tiny"


def test_dense_mac_count_tiny(tiny_models):
    _, e3 = tiny_models
    # level 0 at 12^3: 1->23, 19->23; level 1 at 6^3: 19->29, 24->29, out 24->9; 126 taps incl. self-connection
    want = 126 * (12**3 * (23 * 1 + 23 * 19) + 6**3 * (29 * 19 + 29 * 24 + 9 * 24))
    assert bench_torch.e3cnn_dense_macs(e3) == want

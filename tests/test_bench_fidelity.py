"""The open-loop fidelity benchmarks (bench_jnd, bench_pareto) and their statistics, on tiny data."""

import importlib
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import jnd_patch

ROOT = Path(__file__).resolve().parents[1]
OFT_POLICY = ROOT / "checkpoints" / "bc-oft-object0"


@pytest.fixture(scope="module")
def bench():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        yield {name: importlib.import_module(name) for name in ("fidelity", "bench_jnd", "bench_pareto")}
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))


# ---- statistics -----------------------------------------------------------------------------
def test_sign_test_exact_values(bench):
    sign_test = bench["fidelity"].sign_test
    assert sign_test(np.ones(10)) == pytest.approx(2 / 2**10)
    assert sign_test(np.array([1.0, -1.0, 1.0, -1.0])) == 1.0
    # ties are dropped: 3 wins, 0 losses, 5 ties -> n = 3
    assert sign_test(np.array([1.0, 1.0, 1.0, 0, 0, 0, 0, 0])) == pytest.approx(2 / 8)
    # 8 wins 2 losses: 2 * (C(10,0) + C(10,1) + C(10,2)) / 2^10
    diff = np.array([1.0] * 8 + [-1.0] * 2)
    assert sign_test(diff) == pytest.approx(2 * (1 + 10 + 45) / 1024)


def test_bootstrap_interval_brackets_the_mean(bench):
    f = bench["fidelity"]
    diff = np.random.default_rng(0).normal(0.5, 1.0, 200)
    lo, hi = f.bootstrap_interval(diff)
    assert lo < diff.mean() < hi and hi - lo < 0.5
    assert f.bootstrap_interval(np.full(7, 0.25)) == pytest.approx((0.25, 0.25))


def test_paired_orientation_follows_the_metric(bench):
    f = bench["fidelity"]
    setting = f.Setting("budgeted", 0.5)
    a = f.Result(setting, "a", {"KL": [0.1, 0.2, 0.3], "agree": [1.0, 1.0, 0.5]})
    b = f.Result(setting, "b", {"KL": [0.2, 0.4, 0.3], "agree": [0.5, 1.0, 0.0]})
    kl = f.paired(a, b, "KL")  # lower KL is better: a wins twice, ties once
    assert (kl.wins, kl.losses) == (2, 0) and kl.mean_diff == pytest.approx(0.1)
    agree = f.paired(a, b, "agree")  # higher agreement is better
    assert (agree.wins, agree.losses) == (2, 0) and agree.mean_diff == pytest.approx(1 / 3)
    assert f.best_proxy([a, b], "KL", ()).ranker == "a" and f.best_proxy([a, b], "agree", ["a"]).ranker == "b"


def test_constant_estimator_gives_every_token_the_same_tolerance(bench):
    cfg = jnd_patch.EstimatorConfig(dim=64, grid=(16, 16), views=2, bound=0.25, backbone="custom")
    est = bench["fidelity"].constant_estimator(cfg)
    scores = est.scores(torch.randn(1, 512, 64), kind="abs")
    assert torch.allclose(scores, torch.full_like(scores, 0.25 * 0.5 * math.sqrt(64)), atol=1e-5)


# ---- the scripts end to end -----------------------------------------------------------------
@pytest.fixture(scope="module")
def demo_file(tmp_path_factory):
    """Two LIBERO-layout demonstrations of 17 frames (3 OFT queries each at stride 8)."""
    h5py = pytest.importorskip("h5py")
    path = tmp_path_factory.mktemp("demos") / "pick_up_the_soup_demo.hdf5"
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        for d in range(2):
            obs = f.create_group(f"data/demo_{d}/obs")
            base = rng.integers(0, 256, (1, 128, 128, 3), dtype=np.uint8)
            for cam in ("agentview_rgb", "eye_in_hand_rgb"):
                frames = np.repeat(base, 17, axis=0)
                frames[:, 40:70, 40:70] = rng.integers(0, 256, (17, 30, 30, 3), dtype=np.uint8)  # a changing patch
                obs.create_dataset(cam, data=frames)
            obs.create_dataset("ee_states", data=rng.standard_normal((17, 6)).astype(np.float32) * 0.1)
            obs.create_dataset("gripper_states", data=np.full((17, 2), 0.03, dtype=np.float32))
    return path


@pytest.mark.skipif(not (OFT_POLICY / "jnd-estimator.safetensors").exists(), reason="shipped estimator missing")
def test_bench_jnd_and_pareto_run_and_resume(bench, demo_file, tmp_path, capsys):
    est = str(OFT_POLICY / "jnd-estimator.safetensors")
    out = tmp_path / "jnd.json"
    argv = ["--policy", str(OFT_POLICY), "--estimator", est, "--demos", str(demo_file), "--demo-ids", "0", "1",
            "--settings", "budgeted:0.5", "strict_guarded:0.6", "--rankers", "jnd", "random", "vla_cache",
            "--out", str(out)]
    rows = bench["bench_jnd"].main(argv)
    assert [(r.setting.label, r.ranker) for r in rows] == [
        ("budgeted 0.5", "random"), ("budgeted 0.5", "vla_cache"), ("budgeted 0.5", "jnd"),
        ("strict_guarded 0.6", "random"), ("strict_guarded 0.6", "vla_cache"), ("strict_guarded 0.6", "jnd")]
    for r in rows:
        assert len(r.flops) == 4 and set(r.metrics) == {"L1", "grip"}  # 2 demos x (3 queries - 1)
        assert all(a == pytest.approx(0.5 if r.setting.policy == "budgeted" else 0.6, abs=0.01) for a in r.achieved)
        assert all(0 < f < 1 for f in r.flops) and all(v >= 0 for v in r.metrics["L1"])
    assert next(r for r in rows if r.ranker == "random").seeds == 3
    printed = capsys.readouterr().out
    assert "paired: jnd against the best proxy" in printed and "| budgeted 0.5 | chunk L1 | jnd |" in printed
    saved = json.loads(out.read_text())
    assert saved["meta"]["demo_ids"] == [0, 1] and len(saved["results"]) == 6
    again = bench["bench_jnd"].main(argv)  # resumed: nothing recomputed, the same numbers
    assert "for 0 rows" in capsys.readouterr().out
    assert [r.metrics for r in again] == [r.metrics for r in rows]

    plot = tmp_path / "pareto.png"
    prows = bench["bench_pareto"].main(["--policy", str(OFT_POLICY), "--estimator", est, "--demos", str(demo_file),
                                        "--demo-ids", "0", "1", "--margins", "0.5", "--rankers", "vla_cache",
                                        "--from", str(out), "--out", str(tmp_path / "pareto.json"),
                                        "--plot", str(plot)])
    labels = [(r.setting.label, r.ranker) for r in prows]
    assert ("strict_guarded 0.6", "vla_cache") in labels  # read from bench_jnd's results
    assert ("jnd_threshold 1 margin=0.5", "jnd") in labels
    assert ("jnd_threshold 1 margin=0.5", "constant tolerance") in labels
    assert ("jnd_threshold 0.8 margin=100.0", "jnd") in labels
    capped = next(r for r in prows if r.setting.label == "jnd_threshold 0.8 margin=100.0" and r.ranker == "jnd")
    assert capped.achieved == [round(0.8 * 512) / 512] * 4  # the cap binds: the exact budget
    assert plot.stat().st_size > 1000
    assert "what the learned tolerance adds" in capsys.readouterr().out

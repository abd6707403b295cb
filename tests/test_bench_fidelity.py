"""The open-loop fidelity benchmarks (bench_jnd, bench_pareto) and their statistics, on tiny data."""

import importlib
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from shipped import SHIPPED
from test_benchmarks import assert_results_page

import jnd_patch

ROOT = Path(__file__).resolve().parents[1]
OFT_POLICY = SHIPPED["oft"]


@pytest.fixture(scope="module")
def bench():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        names = ("fidelity", "bench_jnd", "bench_pareto", "bench_estimator", "bench_policy", "bench_query")
        yield {name: importlib.import_module(name) for name in names}
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))


# ---- statistics -----------------------------------------------------------------------------
def test_settings_parse_views_booleans_and_numbers(bench):
    parse = bench["bench_jnd"].parse_setting
    assert parse("budgeted:0.875:compress_views=0+1").options == (("compress_views", (0, 1)),)
    s = parse("budgeted:0.75:per_view_budget=True,prune_layer=4")
    assert s.options == (("per_view_budget", True), ("prune_layer", 4)) and s.ratio == 0.75
    assert isinstance(s.options[1][1], int)  # layer indices stay integers
    assert parse("jnd_threshold:0.6:margin=0.15").options == (("margin", 0.15),)


def test_primary_kept_is_the_first_views_share_of_the_kept_tokens(bench):
    report = jnd_patch.StepReport(step=1, policy="budgeted", ranker="jnd", num_visual=8)
    report.selected = torch.tensor([0, 1, 2, 5])  # 1 of view 0's 4 kept, 3 of view 1's
    assert bench["fidelity"].primary_kept(report, 2) == pytest.approx(1 / 4)
    report.selected = None  # nothing compressed (a first step): half in each view
    assert bench["fidelity"].primary_kept(report, 2) == pytest.approx(0.5)


def test_margin_rule_names_the_smallest_margin_that_meets_the_flops_target(bench):
    f = bench["fidelity"]

    def row(cap, margin, flops, ranker="jnd"):
        return f.Result(f.Setting("jnd_threshold", cap, (("margin", margin),)), ranker, flops=flops)

    rows = [row(0.6, 0.5, [0.70, 0.60]), row(0.6, 2.0, [0.50, 0.56]), row(0.6, 1.0, [0.56, 0.52]),
            row(0.6, 0.25, [0.1, 0.1], ranker="constant tolerance"), row(0.8, 1.0, [0.9, 0.9]),
            f.Result(f.Setting("strict_guarded", 0.6), "jnd", flops=[0.1])]
    text = bench["bench_jnd"].margin_choice(rows, 0.55)
    assert "- cap 0.6: margin 1 (" in text  # 1.0 (0.54) and 2.0 (0.53) meet 0.55; 0.5 (0.65) does not
    assert "- cap 0.8: no margin meets it" in text
    assert "0.25" not in text  # the constant-tolerance control is not the estimator's rule


def test_settings_parse_to_one_label_whatever_the_option_order(bench):
    parse = bench["bench_jnd"].parse_setting
    a, b = parse("budgeted:0.875:per_view_budget=True,compress_views=0"), parse(
        "budgeted:0.875:compress_views=0,per_view_budget=True")
    assert a == b and a.label == "budgeted 0.875 compress_views=(0,) per_view_budget=True"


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
    lo, hi = f.bootstrap_interval(diff, np.ones(200))
    assert lo < diff.mean() < hi and hi - lo < 0.5
    assert f.bootstrap_interval(np.full(7, 0.5), np.full(7, 2)) == pytest.approx((0.25, 0.25))


def test_paired_orientation_follows_the_metric(bench):
    f = bench["fidelity"]
    setting = f.Setting("budgeted", 0.5)
    a = f.Result(setting, "a", {"KL": [0.1, 0.2, 0.3], "agree": [1.0, 1.0, 0.5]}, lengths=[1, 1, 1])
    b = f.Result(setting, "b", {"KL": [0.2, 0.4, 0.3], "agree": [0.5, 1.0, 0.0]}, lengths=[1, 1, 1])
    kl = f.paired(a, b, "KL")  # lower KL is better: a wins twice, ties once
    assert (kl.wins, kl.losses) == (2, 0) and kl.mean_diff == pytest.approx(0.1)
    agree = f.paired(a, b, "agree")  # higher agreement is better
    assert (agree.wins, agree.losses) == (2, 0) and agree.mean_diff == pytest.approx(1 / 3)
    assert f.best_proxy([a, b], "KL", ()).ranker == "a" and f.best_proxy([a, b], "agree", ["a"]).ranker == "b"


def test_paired_counts_episodes_not_pairs(bench):
    """The pairs of one episode are not independent (one scene, stale K/V from its earlier queries): the
    sign test counts episodes and the interval resamples episodes. The first version counted pairs,
    so one long episode where a wins 30 pairs gave p ~ 1e-9; as one episode against two it is p = 1."""
    f = bench["fidelity"]
    setting = f.Setting("budgeted", 0.5)
    a = f.Result(setting, "a", {"L1": [0.1] * 30 + [0.5, 0.5]}, lengths=[30, 0, 1, 1])  # an unscored episode
    b = f.Result(setting, "b", {"L1": [0.2] * 30 + [0.4, 0.4]}, lengths=[30, 0, 1, 1])
    p = f.paired(a, b, "L1")
    assert (p.wins, p.losses, p.p) == (1, 2, 1.0)
    assert p.mean_diff == pytest.approx((30 * 0.1 - 2 * 0.1) / 32)  # still the mean per pair
    lo, hi = p.interval  # resampling three episodes: all-a-wins (+0.1) and all-b-wins (-0.1) both possible
    assert lo < 0 < hi
    for other in (f.Result(setting, "b", {"L1": [0.2] * 32}, lengths=[31, 0, 1, 0]),
                  f.Result(setting, "b", {"L1": [0.2] * 32})):  # other episodes; saved without lengths
        with pytest.raises(ValueError, match="not on the same scored episodes"):
            f.paired(a, other, "L1")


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
    page = tmp_path / "results" / "jnd.md"
    again = bench["bench_jnd"].main([*argv, "--markdown", str(page)])  # resumed: nothing recomputed, same numbers
    assert "for 0 rows" in capsys.readouterr().out
    assert [r.metrics for r in again] == [r.metrics for r in rows]
    text = assert_results_page(page, "python benchmarks/bench_jnd.py")
    assert "--markdown" in text and "| budgeted 0.5 | chunk L1 | jnd |" in text and "paired: jnd" in text
    # rows measured otherwise are refused, not resumed under this run's command (the first version skipped
    # them by label: a --max-queries 2 try then stood in for the full run)
    with pytest.raises(SystemExit, match=r"measured otherwise \(pairs: 4 there, 2 now"):
        bench["bench_jnd"].main([*argv, "--max-queries", "2"])
    assert r.lengths == [2, 2]  # the episodes, the paired tests' unit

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
    assert len(labels) == len(set(labels))

    # resumed from --out AND reading --from: each row once (the fixed-ratio rows used to come twice)
    page = tmp_path / "results" / "pareto.md"
    again = bench["bench_pareto"].main(["--policy", str(OFT_POLICY), "--estimator", est, "--demos", str(demo_file),
                                        "--demo-ids", "0", "1", "--margins", "0.5", "--rankers", "vla_cache",
                                        "--from", str(out), "--out", str(tmp_path / "pareto.json"),
                                        "--plot", str(plot), "--markdown", str(page)])
    printed = capsys.readouterr().out
    assert "0 rows to run" in printed
    assert [(r.setting.label, r.ranker) for r in again] == labels
    assert printed.count("| strict_guarded 0.6 | vla_cache |") == 1
    saved = json.loads((tmp_path / "pareto.json").read_text())["results"]
    assert len(saved) == len({(r["setting"], r["ranker"]) for r in saved}) == len(labels)
    text = assert_results_page(page, "python benchmarks/bench_pareto.py")
    assert text.count("| strict_guarded 0.6 | vla_cache |") == 1 and "](../pareto.png)" in text


def test_pareto_rows_are_unique_and_the_newest_wins(bench):
    f, unique_rows = bench["fidelity"], bench["bench_pareto"].unique_rows
    fixed, threshold = f.Setting("strict_guarded", 0.6), f.Setting("jnd_threshold", 1.0, (("margin", 0.5),))
    resumed = [f.Result(fixed, "vla_cache", {"L1": [1.0]}), f.Result(threshold, "jnd", {"L1": [2.0]})]
    source = [f.Result(fixed, "vla_cache", {"L1": [3.0]}), f.Result(fixed, "fastv", {"L1": [4.0]})]
    now = [f.Result(threshold, "jnd", {"L1": [5.0]})]
    rows = unique_rows(resumed, source, now)
    assert sorted((r.setting.label, r.ranker, r.metrics["L1"][0]) for r in rows) == [
        ("jnd_threshold 1 margin=0.5", "jnd", 5.0), ("strict_guarded 0.6", "fastv", 4.0),
        ("strict_guarded 0.6", "vla_cache", 3.0)]
    assert unique_rows(resumed + resumed) == resumed  # repeats inside one group too


def test_pareto_plot_has_axes_units_and_an_outside_legend(bench, tmp_path):
    pytest.importorskip("matplotlib")
    from PIL import Image

    f, bp = bench["fidelity"], bench["bench_pareto"]
    rows = [f.Result(f.Setting("strict_guarded", r), k, {"L1": [r * (2 if k == "random" else 1)], "grip": [1 - r]},
                     flops=[1 - 0.8 * r]) for r in (0.3, 0.6, 0.8) for k in ("vla_cache", "random")]
    rows += [f.Result(f.Setting("jnd_threshold", 1.0, (("margin", m),)), "jnd", {"L1": [0.1 * m], "grip": [0.9]},
                      flops=[0.6 - 0.05 * m]) for m in (0.5, 1.0)]
    out = tmp_path / "plot.png"
    bp.plot(rows, ["L1", "grip"], out, "policy")
    width, height = Image.open(out).size
    assert width > 2 * height > 600  # two panels side by side plus the legend column
    assert set(bp.UNITS) == set(f.METRICS)
    assert bp.plot_groups(rows).keys() == {"vla_cache", "random", "threshold (jnd)"}


def test_bench_estimator_markdown_page(bench, tmp_path, capsys):
    page = tmp_path / "estimator.md"
    rows = bench["bench_estimator"].main([
        "--source", "synthetic", "--train-episodes", "2", "--eval-episodes", "1", "--steps-per-episode", "3",
        "--eval-steps", "3", "--train-steps", "2", "--batch-size", "1", "--ranker", "jnd", "random",
        "--markdown", str(page)])
    assert {r["ranker"] for r in rows} == {"jnd", "random"} and len(rows) == 8
    text = assert_results_page(page, "python benchmarks/bench_estimator.py")
    assert "--source synthetic" in text and "| strict_guarded 0.6 | jnd |" in text and "training: 2 steps" in text
    assert "| strict_guarded 0.6 | jnd |" in capsys.readouterr().out  # still printed too


def _bc_demos(out: Path, count: int = 4, steps: int = 12, res: int = 32) -> Path:
    """LIBERO-layout demonstrations whose action follows a bright square (tests/test_policies.py's)."""
    from types import SimpleNamespace

    from test_policies import _fake_result

    from jnd_patch.libero import demos

    task = SimpleNamespace(name="pick_up_the_soup", suite="libero_object", task_id=0,
                           instruction="pick up the soup", bddl_file="soup.bddl")
    out.mkdir(parents=True, exist_ok=True)
    for index in range(count):
        result = _fake_result(index, steps=steps, res=res)
        demos.write_demo(demos.demo_file(out, task.name), task, result)
    return out


def test_bench_policy_markdown_page(bench, tmp_path):
    pytest.importorskip("h5py")
    from jnd_patch.training import policy_data
    from jnd_patch.training.policy_train import BCConfig, train

    demos = _bc_demos(tmp_path / "demos")
    cache = policy_data.build_cache(demos, tmp_path / "cache", views=2, progress=False)
    cfg = BCConfig(family="oft", steps=2, batch_size=2, warmup=1, heldout=0.5, eval_every=2, eval_frames=4,
                   save_every=2, hidden=32, layers=2, channels=8, vision_dim=16)
    train(cache, cfg, tmp_path / "policy", progress=False, command="test")
    page = tmp_path / "policy.md"
    assert bench["bench_policy"].main(["--policy", str(tmp_path / "policy"), "--demos", str(demos), "--cache",
                                       str(tmp_path / "cache"), "--frames", "3", "--markdown", str(page)]) == 0
    text = assert_results_page(page, "python benchmarks/bench_policy.py")
    assert "| heldout |" in text and "| random stand-in |" in text and "Vision dependence on 3" in text


def _suite_policy(tmp_path, heldout: float = 0.5):
    """Two task files of 4 fake demos (demo_1 of the first torn), their BC cache and a 1-step OFT policy
    trained on it with ``heldout`` of the demos held out: (demo directory, cache, policy directory)."""
    pytest.importorskip("h5py")
    from types import SimpleNamespace

    import h5py
    from test_policies import _fake_result

    from jnd_patch.libero import demos
    from jnd_patch.training import policy_data
    from jnd_patch.training.policy_train import BCConfig, train

    root = tmp_path / "suite"
    root.mkdir()
    for t, name in enumerate(("pick_up_the_soup", "pick_up_the_milk")):
        task = SimpleNamespace(name=name, suite="libero_object", task_id=t, instruction=name.replace("_", " "),
                               bddl_file=f"{name}.bddl")
        for index in range(4):
            demos.write_demo(demos.demo_file(root, name), task, _fake_result(index, seed=10 * t))
    with h5py.File(demos.demo_file(root, "pick_up_the_soup"), "a") as f:
        f["data/demo_1"].attrs["complete"] = False
    cache = policy_data.build_cache(root, tmp_path / "cache", views=2, progress=False)
    assert cache.num_episodes == 7
    cfg = BCConfig(family="oft", steps=1, batch_size=2, warmup=1, heldout=heldout, eval_every=1, eval_frames=4,
                   save_every=1, hidden=32, layers=2, channels=8, vision_dim=16)
    train(cache, cfg, tmp_path / "policy", progress=False, command="test")
    return root, cache, tmp_path / "policy"


def test_heldout_sources_map_a_suite_policys_episode_ids_back_to_files(bench, tmp_path):
    """A policy trained on a directory of task files names its held-out demos by cache episode id; the
    benchmarks read them back from the right file and ``demo_i``, a torn demo (skipped by the cache, so
    the ids no longer equal the demo indices) included. Planted bug: map id -> ``demo_{id}`` of the first
    file, and the proprio / instruction checks fail."""
    from test_policies import _fake_result

    from jnd_patch.libero import demos

    root, cache, _ = _suite_policy(tmp_path)
    fid = bench["fidelity"]
    held = fid.heldout_demos(tmp_path / "policy")
    sources = fid.heldout_sources(tmp_path / "policy", root)
    episodes = fid.query_episodes(sources, views=2, stride=1, max_queries=None)
    assert len(held) == len(sources) == len(episodes) >= 3
    assert {p.name for p, _ in sources} == {"pick_up_the_soup_demo.hdf5", "pick_up_the_milk_demo.hdf5"}
    for e, ep in zip(held, episodes, strict=True):
        rows = cache.episode_rows(np.array([e]))
        assert ep[0].instruction == cache.instructions[e] and len(ep) == len(rows)
        np.testing.assert_allclose(np.stack([s.proprio for s in ep]), cache.proprio[rows], rtol=1e-6)
    from types import SimpleNamespace
    task = SimpleNamespace(name="pick_up_the_milk", suite="libero_object", task_id=1,
                           instruction="pick up the milk", bddl_file="pick_up_the_milk.bddl")
    demos.write_demo(demos.demo_file(root, "pick_up_the_milk"), task, _fake_result(9))
    with pytest.raises(SystemExit, match="pass the policy's own demos"):
        fid.heldout_sources(tmp_path / "policy", root)


def test_validation_sources_are_the_demo_shards_validation_part(bench, tmp_path):
    """``--validation OUT/split.json`` replays the demos ``demo_shards`` set apart to choose the estimator:
    the first training demo of each file, none of the held-out ones, read from the right files; a split
    without its files in ``--demos`` or a second way of picking the demos is refused."""
    from types import SimpleNamespace

    from jnd_patch.training.demo_shards import estimator_split

    root, _, policy = _suite_policy(tmp_path, heldout=0.3)
    fid = bench["fidelity"]
    split = estimator_split(policy, root, validation_per_task=1)
    (tmp_path / "split.json").write_text(json.dumps(split))
    sources = fid.validation_sources(tmp_path / "split.json", root)
    assert sources == [(root / name, ids[0]) for name, ids in sorted(split["validation"].items())]
    assert len(sources) == 2 and not set(sources) & set(fid.heldout_sources(policy, root))
    args = SimpleNamespace(validation=str(tmp_path / "split.json"), demo_ids=None, demos=str(root), policy=policy)
    assert fid.selected_sources(args)[1] == sources
    with pytest.raises(SystemExit, match="pass one of them"):
        fid.selected_sources(SimpleNamespace(**{**vars(args), "demo_ids": [0]}))
    with pytest.raises(SystemExit, match="not in --demos"):
        fid.validation_sources(tmp_path / "split.json", tmp_path)
    with pytest.raises(SystemExit, match="not a demo_shards split.json"):
        fid.validation_sources(tmp_path / "nothing.json", root)


def test_bench_query_times_every_row_on_the_same_queries(bench, demo_file, tmp_path, capsys):
    """Every row answers the same timed queries (the first of each episode untimed); vanilla's paired
    ratio is 1, pruning spends fewer FLOPs, and a row without vanilla, a jnd row without an estimator
    or a threshold row without a margin is refused."""
    bench_query = bench["bench_query"]
    est = str(OFT_POLICY / "jnd-estimator.safetensors")
    page = tmp_path / "query.md"
    common = ["--policy", str(OFT_POLICY), "--demos", str(demo_file), "--demo-ids", "0", "1"]
    assert bench_query.main([*common, "--estimator", est, "--margin", "0.5", "--passes", "1", "--rows", "none",
                             "budgeted:0.875:jnd", "jnd_threshold:0.6:jnd", "--markdown", str(page)]) == 0
    text = assert_results_page(page, "python benchmarks/bench_query.py")
    rows = {line.split(" | ")[0][2:]: line.split(" | ") for line in text.splitlines() if line.startswith("| ")
            and not line.startswith("| row") and not line.startswith("|---")}
    assert set(rows) == {"none", "budgeted:0.875:jnd", "jnd_threshold:0.6:jnd"}
    assert {r[1] for r in rows.values()} == {"4"}  # 2 demos x (3 queries - the untimed first)
    assert rows["none"][3] == "1.000" and rows["none"][6] == "1.000"
    assert float(rows["budgeted:0.875:jnd"][6]) < 0.6 and rows["budgeted:0.875:jnd"][7].startswith("0.875")
    for bad, why in ((["--rows", "budgeted:0.875:vla_cache"], "needs none"), (["--rows", "none", "budgeted:0.875:jnd"],
                     "pass --estimator"), (["--rows", "none", "jnd_threshold:0.6:jnd", "--estimator", est],
                     "pass --margin"), (["--rows", "none", "budgeted:x:jnd"], "POLICY:RATIO:RANKER")):
        with pytest.raises(SystemExit):
            bench_query.parse_args([*common, *bad])
        assert why in capsys.readouterr().err


# ---- bench_lost_episodes: which episodes, and the replay cache ------------------------------------
@pytest.fixture(scope="module")
def lost():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        yield importlib.import_module("bench_lost_episodes")
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))


def test_lost_and_kept_are_the_episodes_vanilla_won_split_by_the_row(lost):
    from test_paired import rec

    eps = [("libero_object", t, i) for t in range(2) for i in range(3)]
    vanilla = [True, True, False, True, True, False]
    row = [False, True, True, False, True]  # the last episode is not in the row: neither group
    records = [rec("none", 0.0, "-", e, s) for e, s in zip(eps, vanilla, strict=True)]
    records += [rec("budgeted", 0.875, "jnd", e, s) for e, s in zip(eps, row, strict=False)]
    records += [rec("budgeted", 0.875, "random", e, True, row_id="Q") for e in eps]
    groups, vanilla_records = lost.split_episodes(records, "budgeted_0.875_jnd")
    assert groups == {"lost": [eps[0], eps[3]], "kept": [eps[1], eps[4]]}
    assert set(vanilla_records) == set(eps)
    with pytest.raises(jnd_patch.JNDPatchError, match="budgeted_0.875_jnd"):  # names the rows there are
        lost.split_episodes(records, "budgeted_0.5_jnd")
    # a second setting of the same label (another --option): the bare label is ambiguous, and the
    # error names both rows as the paired page does; the tagged name picks one
    records += [rec("budgeted", 0.875, "jnd", e, True, row_id="P") for e in eps]
    with pytest.raises(jnd_patch.JNDPatchError, match=r"names 2 rows.*'budgeted_0.875_jnd \[P\]'"):
        lost.split_episodes(records, "budgeted_0.875_jnd")
    assert lost.split_episodes(records, "budgeted_0.875_jnd [R]")[0] == groups
    assert lost.split_episodes(records, "budgeted_0.875_jnd [P]")[0] == {"lost": [], "kept": [eps[0], eps[1], eps[3],
                                                                                               eps[4]]}
    # records of a second model with the same rows: which model's row is meant is refused, not guessed
    # (the first version took the first match)
    records += [rec("none", 0.0, "-", e, True, model="m2") for e in eps]
    records += [rec("budgeted", 0.875, "jnd", e, True, model="m2", row_id=r) for r in "RP" for e in eps]
    with pytest.raises(jnd_patch.JNDPatchError, match=r"a row of 2 models \(m, m2\); pass --records of one model"):
        lost.split_episodes(records, "budgeted_0.875_jnd [R]")


def test_lost_episodes_score_with_the_estimator_the_rows_ran_with(lost):
    # the first version always took MODEL/jnd-estimator.safetensors, whatever the records' rows used
    records = [{"estimator": "est/a.safetensors"}, {"estimator": "est/a.safetensors"}, {"estimator": None}]
    assert lost.records_estimator(records) == "est/a.safetensors"
    with pytest.raises(jnd_patch.JNDPatchError, match=r"2 estimator files \(est/a.safetensors, est/b.safetensors\)"):
        lost.records_estimator([*records, {"estimator": "est/b.safetensors"}])


def test_per_episode_and_phase_cut_pairs_back_into_episodes(lost):
    assert lost.per_episode([1.0, 2.0, 3.0, 4.0, 5.0], [2, 0, 3]) == [[1.0, 2.0], [], [3.0, 4.0, 5.0]]
    with pytest.raises(ValueError, match="do not fill"):
        lost.per_episode([1.0, 2.0], [3])
    open_chunk, closed_chunk = torch.ones(8, 7), torch.zeros(8, 7)
    mostly_open = torch.ones(8, 7)
    mostly_open[:3, 6] = 0.0
    # the first query of each episode is not scored (no previous step), so it has no phase either
    phases = lost.gripper_open([[closed_chunk, open_chunk, mostly_open], [open_chunk, closed_chunk]])
    assert phases == [True, True, False]


def test_the_replay_cache_is_used_only_when_its_actions_match_the_record(lost, tmp_path):
    from jnd_patch.training.data import ShardWriter

    ep = ("libero_object", 3, 4)
    frames = np.arange(2 * 2 * 224 * 224 * 3, dtype=np.int64).astype(np.uint8).reshape(2, 2, 224, 224, 3)
    proprio = np.array([[0.5] * 8, [0.25] * 8], dtype=np.float32)
    with ShardWriter(lost.frames_dir_of(tmp_path, ep), description={"actions_sha256": "abc"}) as w:
        for i, step in enumerate((0, 8)):
            w.add(frames[i], "pick it", proprio[i], episode=4, step=step)
    # no policy is needed: a cached episode is not rolled out again
    assert lost.replay_vanilla(None, ep, {"actions_sha256": "abd", "seed": 7}, tmp_path) is None
    obs = lost.replay_vanilla(None, ep, {"actions_sha256": "abc", "seed": 7}, tmp_path)
    assert [o.step for o in obs] == [0, 8] and {o.instruction for o in obs} == {"pick it"}
    assert np.array_equal(obs[1].frames, frames[1]) and np.array_equal(obs[1].proprio, proprio[1])


def test_a_replayed_episode_is_cached_with_its_frames_as_the_model_saw_them(lost, tmp_path, monkeypatch):
    """The rollout's images need not be C-contiguous (a view of a transposed buffer): the cache
    must read back the frames the model saw, not their memory order. Planted bug, the first
    version's: put back ``frames_file`` and ``replay_vanilla`` of ``git show
    25e0f59^:benchmarks/bench_lost_episodes.py`` (``np.stack`` of the images saved with
    ``safetensors.numpy.save_file``); the frames read back scrambled and this fails."""
    import types

    import jnd_patch.libero as libero
    from jnd_patch.libero.episode import Observation

    ep = ("libero_object", 2, 5)
    frames = np.random.default_rng(0).integers(0, 256, (3, 2, 224, 224, 3), dtype=np.uint8)
    seen = []

    def fake_run_episode(policy, task, trial, *, on_query, seed, **_):
        assert (task.name, trial) == ("task 2", 5)
        for q in range(3):  # each view a transposed buffer's transpose (rows and columns swapped in memory)
            images = [np.ascontiguousarray(frames[q, v].transpose(1, 0, 2)).transpose(1, 0, 2) for v in range(2)]
            on_query(Observation(images, "put it in the basket", np.full(8, q, np.float32), 8 * q))
            seen.append(images)
        return types.SimpleNamespace(actions_sha256="d1")

    class FakeTask:
        name = "task 2"

        def close(self):
            pass

    monkeypatch.setattr(libero, "run_episode", fake_run_episode)
    monkeypatch.setattr(libero, "load_tasks", lambda suite, ids: [FakeTask()] if ids == [2] else [])
    obs = lost.replay_vanilla(None, ep, {"actions_sha256": "d1", "seed": 7}, tmp_path)
    assert not seen[0][0].flags.c_contiguous  # the case under test really is non-contiguous
    assert [o.step for o in obs] == [0, 8, 16]
    for q, o in enumerate(obs):
        assert np.array_equal(np.asarray(o.frames), frames[q]), f"query {q}: frames differ from the rollout's"
    # a second call reads the cache (the fake would append again if it rolled out)
    assert len(lost.replay_vanilla(None, ep, {"actions_sha256": "d1", "seed": 7}, tmp_path)) == 3 and len(seen) == 3


def test_the_summary_has_one_line_per_setting_ranker_and_group(lost, bench):
    f = bench["fidelity"]

    def res(setting, ranker, l1):
        return f.Result(f.Setting("budgeted", 0.875, setting), ranker, {"L1": l1})

    joint, split = (), (("per_view_budget", True),)
    by_group = {"lost": [res(joint, "jnd", [1.0, 3.0, 2.0]), res(split, "jnd", [5.0, 7.0, 6.0])],
                "kept": [res(joint, "jnd", [0.5]), res(split, "jnd", [0.25])]}
    text = lost.summary_table(by_group, {"lost": [2, 1], "kept": [1]}, {"lost": [True, False, False], "kept": [True]})
    rows = text.splitlines()[2:]
    assert len(rows) == 4
    # the per-view row is its own line, not the joint row repeated: worst per episode (3 and 2 -> 2.5)
    assert rows[0].startswith("| budgeted 0.875 | jnd | lost | 2 | 3 | 2.0000 | 2.5000 | 1.0000 (1) | 2.5000 (2) |")
    assert rows[2].startswith("| budgeted 0.875 per_view_budget=True | jnd | lost | 2 | 3 | 6.0000 | 6.5000 |")
    assert rows[3].startswith("| budgeted 0.875 per_view_budget=True | jnd | kept | 1 | 1 | 0.2500 |")

"""The speed benchmarks' entry points at tiny sizes on CPU: structure and sanity, never timings."""

import ast
import importlib
import importlib.util
import re
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
BENCHMARKS = ROOT / "benchmarks"
TINY = ["--hidden", "64", "--layers", "4", "--repeats", "1", "--warmup", "1"]
ABSOLUTE = re.compile(r"(?<![\w.:~/])/[\w.+-]+/")  # the start of an absolute path: /tmp/..., /work/...


def assert_results_page(path: Path, command: str) -> str:
    """A --markdown page: it names the command that wrote it (relative), the commit and the machine."""
    text = path.read_text()
    assert text.startswith("# ") and f"- Written by: `{command} " in text, text[:400]
    assert "- Commit: `" in text and "- Machine: " in text
    assert str(ROOT) not in text and not ABSOLUTE.search(text), ABSOLUTE.findall(text)
    return text


@pytest.fixture(scope="module")
def bench_modules():
    sys.path.insert(0, str(BENCHMARKS))
    try:
        names = ("bench_speed", "bench_scaling", "speed_measure", "speed_profile")
        yield {name: importlib.import_module(name) for name in names}
    finally:
        sys.path.remove(str(BENCHMARKS))


@pytest.fixture(scope="module")
def speed_run(bench_modules):
    argv = [*TINY, "--settings", "strict_guarded:0.8", "budgeted:0.875", "--ranker", "jnd", "fastv", "--profile"]
    return bench_modules["bench_speed"].main(argv)["openvla"]


def test_oracle_row_for_every_compressed_setting(speed_run):
    results = speed_run["results"]
    assert list(results) == ["vanilla", "strict_guarded 0.8 jnd", "strict_guarded 0.8 fastv",
                             "budgeted 0.875 jnd", "budgeted 0.875 fastv"]
    seq = results["vanilla"]["rows_plan"][0]
    for name, m in results.items():
        assert m["oracle"] > 0 and m["decoder"] > 0 and m["action"] > 0
        assert 0 < m["efficiency"] and 0 < m["rel_flops"] <= 1
        assert m["cost_action"] == pytest.approx(m["cost_action"])  # finite
        if name == "vanilla":
            assert m["rows_oracle"] == [seq] * 4 and m["rel_flops"] == 1.0
            continue
        if name.startswith("budgeted"):  # pruned positions are not attended: one oracle
            assert m["oracle_keys"] == m["oracle"]
        # the oracle ran exactly the rows the patched layers computed (observed on their MLPs)
        assert m["rows_checked"] and m["rows_seen"] == m["rows_plan"] == m["rows_oracle"]
        assert m["rows_plan"][0] == seq and min(m["rows_plan"]) < seq and m["rel_flops"] < 1


def test_store_and_cache_memory_are_measured(speed_run):
    results = speed_run["results"]
    reuse, prune, vanilla = results["strict_guarded 0.8 jnd"], results["budgeted 0.875 jnd"], results["vanilla"]
    assert reuse["store"] > 0 and reuse["store_layers"] > 0
    assert prune["store"] == 0 and vanilla["store"] == 0
    assert prune["cache"] < vanilla["cache"] == reuse["cache"]  # pruned positions never reach the cache


def test_profile_attributes_the_plugin_parts(speed_run):
    profiles = speed_run["profiles"]
    assert set(profiles) == {"strict_guarded 0.8 jnd", "strict_guarded 0.8 fastv", "budgeted 0.875 jnd",
                             "budgeted 0.875 fastv"}
    reuse = profiles["strict_guarded 0.8 jnd"]["patched"].ms
    assert reuse["K/V merge (fresh rows into the stored full-length K/V)"] > 0
    assert reuse["attention recording (entropy, protection, ranker rows)"] > 0
    assert reuse["selection: scores (estimator / ranker)"] > 0
    deferred = "of which selection inside the forward (attention rankers)"
    assert profiles["strict_guarded 0.8 fastv"]["patched"].ms[deferred] > 0
    assert "K/V merge (fresh rows into the stored full-length K/V)" not in profiles["budgeted 0.875 jnd"]["patched"].ms
    assert reuse["planner: frames, RoPE cos/sin, report"] > 0
    for p in profiles.values():
        oracle = p["oracle"].ms
        assert oracle["layer math: matmul (linear)"] > 0 and oracle["total"] > 0
        assert p["patched"].ops["total"] > p["oracle"].ops["total"] > 0
        assert not any(key.startswith(("selection", "planner", "attention recording", "K/V")) for key in oracle)


def test_every_profiled_part_names_a_function_of_the_package(bench_modules):
    """A function renamed or moved away (``_plan_decode`` -> ``StepPlanner.plan_decode``) would silently count
    as layer math: every key of ``PARTS`` must be a function defined somewhere in ``jnd_patch``."""
    defined = {node.name for path in (ROOT / "jnd_patch").rglob("*.py")
               for node in ast.walk(ast.parse(path.read_text()))
               if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))}
    missing = sorted({*bench_modules["speed_profile"].PARTS, "_layer_step"} - defined)
    assert not missing, f"speed_profile.PARTS names no function of jnd_patch: {missing}"


def test_plugin_share_of_an_action_scales_the_profiled_share_to_the_timed_prefill(bench_modules, speed_run):
    sp = bench_modules["speed_profile"]
    profiles = {"strict_guarded 0.8 jnd": speed_run["profiles"]["strict_guarded 0.8 jnd"]}
    patched = profiles["strict_guarded 0.8 jnd"]["patched"].ms
    own = sum(patched.get(key, 0) for key in sp.PLUGIN_ROWS)
    table = sp.profile_table(profiles, "ms", {"strict_guarded 0.8 jnd": (200.0, 1000.0)})
    ms = own / patched["total"] * 200.0
    assert table.splitlines()[-1] == (f"| plugin-only parts in the timed prefill, ms (% of a vanilla action) "
                                      f"| {ms:.1f} ({ms / 10:.1f}%) |")
    assert "timed prefill" not in sp.profile_table(profiles, "ms")
    # what bench_speed passes is in the tables' ms (the results hold seconds)
    results = speed_run["results"]
    timing = bench_modules["bench_speed"].profile_timing(results, ["strict_guarded 0.8 jnd"])
    prefill, action = timing["strict_guarded 0.8 jnd"]
    assert f"{prefill:.1f}" == bench_modules["bench_speed"]._ms(results["strict_guarded 0.8 jnd"]["decoder"])
    assert action == pytest.approx(1e3 * results["strict_guarded 0.8 jnd"]["van_action"]) and action > prefill


def test_row_check_can_fail(bench_modules):
    sm = bench_modules["speed_measure"]
    bad = {"rows_seen": [10, 5], "rows_plan": [10, 5], "rows_oracle": [10, 6]}
    with pytest.raises(AssertionError, match="rows per layer differ"):
        sm.check_rows(sm.VANILLA, bad)


def test_oracle_runs_the_counts_it_is_given(bench_modules):
    sm = bench_modules["speed_measure"]
    from speed_models import ModelSize, build_bench

    bench = build_bench("openvla", ModelSize(layers=3, hidden=64), steps=1)
    embeds = bench.embeds(bench.frames[0])
    seq = embeds.shape[1]
    with torch.no_grad():
        assert sm.oracle_prefill(bench.decoder, embeds, [seq, 40, 7], causal=True) == [seq, 40, 7]


def test_stale_key_oracle_attends_the_reused_positions(bench_modules):
    sm = bench_modules["speed_measure"]
    from speed_models import ModelSize, build_bench

    bench = build_bench("openvla", ModelSize(layers=3, hidden=64), steps=1)
    embeds = bench.embeds(bench.frames[0])
    seq = embeds.shape[1]
    full, cut = torch.arange(seq), torch.cat([torch.arange(1), torch.arange(200, seq)])
    stale = sm.stale_keys(bench.decoder, embeds, [full, cut, cut], [None, torch.arange(1, 200), None],
                          causal=True)
    assert stale[0] is None and stale[2] is None and stale[1].block.shape == (1, 1, 199, 64)
    mask = stale[1].mask  # keys [reused 1..199, kept 0, 200..]: kept row 0 sees only itself
    assert mask.shape == (cut.numel(), seq) and int(mask[0].sum()) == 1 and bool(mask[-1].all())
    with torch.no_grad():
        assert sm.oracle_prefill(bench.decoder, embeds, [seq, cut.numel(), cut.numel()], True, stale) == [
            seq, cut.numel(), cut.numel()]


def test_full_size_code_path_runs_tiny_on_cpu(bench_modules, capsys, tmp_path):
    page = tmp_path / "results" / "speed.md"
    out = bench_modules["bench_speed"].main(["--full-size", "--hidden", "64", "--layers", "2", "--repeats", "1",
                                             "--warmup", "1", "--settings", "strict_guarded:0.8", "budgeted:0.875",
                                             "--markdown", str(page)])
    printed = capsys.readouterr().out
    text = assert_results_page(page, "python benchmarks/bench_speed.py --full-size")
    assert text.count("Paper (its GPU") == 2 and "| budgeted 0.875 jnd |" in text and "--markdown" in text
    assert set(out) == {"openvla", "oft"}
    for run in out.values():
        assert run["dtype"] == torch.bfloat16
        assert set(run["results"]) == {"vanilla", "strict_guarded 0.8 jnd", "budgeted 0.875 jnd"}
        assert all(m["rows_checked"] for name, m in run["results"].items() if name != "vanilla")
    assert printed.count("Paper (its GPU") == 2 and "control Hz" in printed and "596-token prefill" in printed


def test_scaling_sweeps_tokens_and_depth(bench_modules, capsys, tmp_path):
    page = tmp_path / "scaling.md"
    rows = bench_modules["bench_scaling"].main(["--hidden", "64", "--layers", "2", "--views", "1", "2",
                                                "--depths", "2", "3", "--repeats", "1", "--markdown", str(page)])
    assert "| 512 | 2 | 538 |" in assert_results_page(page, "python benchmarks/bench_scaling.py --hidden 64")
    assert [(r["visual"], r["layers"]) for r in rows[::3]] == [(256, 2), (512, 2), (256, 3)]
    for r in rows:
        assert r["efficiency_keys"] > 0
        if r["setting"].startswith("strict_guarded"):
            assert r["store"] == r["expected"] > 0  # bytes of the storages kept alive == the formula
        else:
            assert r["store"] == 0
    assert "| 512 | 2 | 538 |" in capsys.readouterr().out


def test_libero_rollout_markdown_page(tmp_path, capsys):
    """examples/libero_rollout.py --markdown: the tables of a run, and of --merge, as results pages."""
    pytest.importorskip("libero.libero", reason="LIBERO simulator not installed (pip install 'jnd-patch[libero]')")
    spec = importlib.util.spec_from_file_location("libero_rollout", ROOT / "examples" / "libero_rollout.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    out, page = tmp_path / "run", tmp_path / "results" / "libero.md"
    argv = ["--model", "tiny", "--suite", "libero_spatial", "--task-ids", "0", "--trials", "1", "--max-steps", "2",
            "--policy", "none", "--out", str(out), "--no-progress", "--markdown", str(page)]
    assert script.main(argv) == 0
    text = assert_results_page(page, "python examples/libero_rollout.py --model tiny")
    table = (out / "results.md").read_text().strip()
    assert "| Vanilla |" in table and table in text  # the page holds the tables results.md holds
    merged = tmp_path / "merged.md"
    assert script.main(["--merge", "--out", str(out), "--markdown", str(merged)]) == 0
    assert table in assert_results_page(merged, "python examples/libero_rollout.py --merge")
    capsys.readouterr()


FAULT_PROBE = """
import resource, sys, torch
sys.path.insert(0, {benchmarks!r})
import allocator
print(allocator.setup({mode!r}))
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
caches = [torch.zeros(1050 * 1024) for _ in range(64)]  # 32 layers' K and V at 1,050 tokens, width 1,024
counts = []
for _ in range(5):
    before = faults()
    for step in range(6):  # a decode: every cache one row longer each step, the old one freed
        caches = [torch.cat([c, torch.ones(1024)]) for c in caches]
    counts.append(faults() - before)
print(counts)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_pinned_allocator_stops_the_refaulting_that_slowed_decode():
    """A decode's growing caches, as glibc is configured: each new cache is a little larger than
    the last one freed, so it gets a fresh mmap whose every page faults (measured: 405,000-414,000
    faults in every round of 6 steps); pinned, they come from the heap, which settles after the
    first round (measured: 103,000-130,000 in round 1, then 0 or 1,064 in most rounds, with an
    occasional round of 38,000-45,000 where the heap grows once more). The median over rounds 2-5
    is therefore the statistic: an occasional growth round does not move it. Planted bug: make
    ``allocator.pin`` return without calling mallopt, and ``pinned`` faults as ``default``."""
    import statistics
    import subprocess

    medians = {}
    for mode in ("default", "pinned"):
        code = FAULT_PROBE.format(benchmarks=str(BENCHMARKS), mode=mode)
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
        out = out.split("\n")
        assert out[0].startswith("allocator: glibc malloc")
        medians[mode] = statistics.median(ast.literal_eval(out[1])[1:])
    pages = 6 * 64 * 1050 * 1024 * 4 // 4096  # one round of the caches' new pages (about)
    assert medians["default"] > pages // 2 and medians["pinned"] < pages // 20, medians


def test_bench_decode_page(tmp_path):
    """Both allocator modes, each in its own process, three decodes each, on one results page."""
    import subprocess

    page = tmp_path / "decode.md"
    cmd = [sys.executable, str(BENCHMARKS / "bench_decode.py"), "--hidden", "64", "--layers", "2", "--views", "1",
           "--repeats", "1", "--markdown", str(page)]
    subprocess.run(cmd, check=True, capture_output=True, cwd=ROOT)
    text = assert_results_page(page, "python benchmarks/bench_decode.py --hidden 64")
    for mode in ("default", "pinned"):
        for condition in ("vanilla", "after reuse", "after reuse, unpatched"):
            assert f"| {mode} | 256 | {condition} |" in text
    assert "| pinned | 256 | vanilla | " in text and "| 1.000 | 1.000 |" in text


def test_bc_step_cost_table(bench_modules, tmp_path):
    """One row per size and family; parameters counted once for tied embeddings; sizes validated."""
    import bench_bc_step

    page = tmp_path / "bc-step.md"
    rows = bench_bc_step.main(["--sizes", "2x32", "3x64", "--repeats", "1", "--batch-size", "1", "--markdown",
                               str(page)])
    assert [(r["size"], r["family"]) for r in rows] == [("2x32", "oft"), ("2x32", "openvla"), ("3x64", "oft"),
                                                        ("3x64", "openvla")]
    deeper = {r["family"]: r["params"] for r in rows if r["size"] == "3x64"}
    model = bench_bc_step.FAMILIES["oft"](**bench_bc_step.architecture("3x64"))
    assert deeper["oft"] == sum(p.numel() for p in model.parameters())  # parameters() yields a tied one once
    assert "| 3x64 | openvla | 2 / 1 | 256 |" in assert_results_page(page, "python benchmarks/bench_bc_step.py")
    with pytest.raises(SystemExit, match="LAYERSxHIDDEN"):
        bench_bc_step.architecture("8-96")

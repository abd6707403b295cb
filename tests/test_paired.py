"""Paired closed-loop comparisons: exact McNemar, Newcombe's paired interval, pairing of rows, the page, the CLI."""

from __future__ import annotations

import itertools
import math
import random
import statistics
from fractions import Fraction

import pytest

from jnd_patch import JNDPatchError, pages
from jnd_patch.libero import paired, records, tables
from jnd_patch.libero.paired import RowKey

Z = 1.96
EPISODES = [("libero_spatial", t, k) for t in range(5) for k in range(2)]  # 10 episodes


def rec(policy: str, ratio: float, ranker: str, ep: tuple[str, int, int], success: bool, *, model: str = "m",
        row_id: str | None = None, base_id: str = "B", error: str | None = None, interrupted: bool = False,
        time_ns: int = 1, key_tag: str = "", latency: float = 10.0, rel: float = 0.5, ach: float = 0.875,
        wall: float = 12.0) -> dict:
    """A synthetic episode record with every field the paired page and ``tables.summarize`` read."""
    row_id = row_id or (base_id if policy == "none" else "R")
    suite, task, trial = ep
    return {
        "key": f"{model}|{suite}|{task}|{trial}|{policy}|{ratio:g}|{ranker}|{row_id}{key_tag}", "time_ns": time_ns,
        "model": model, "family": "fam", "random_weights": False, "policy": policy, "ratio": ratio, "ranker": ranker,
        "row_id": row_id, "base_id": base_id, "setting": {"seed": 7, "options": {}}, "suite": suite, "task_id": task,
        "trial": trial, "success": success, "error": error, "interrupted": interrupted, "chunk": 1,
        "latency_ms": [latency, latency + 2.0], "flops": [1e12, 1e12], "relative_flops": [rel, rel],
        "achieved": [ach, ach], "timing": "wall", "device": "cpu", "max_steps": None, "wall_s": wall + task,
    }


def row(policy: str, ratio: float, ranker: str, outcomes: list[int], eps=EPISODES, **kw) -> list[dict]:
    return [rec(policy, ratio, ranker, e, bool(s), **kw) for e, s in zip(eps, outcomes, strict=True)]


# ---- exact McNemar --------------------------------------------------------------------------
@pytest.mark.parametrize(("b", "c", "p"), [
    (0, 8, Fraction(2, 256)), (8, 0, Fraction(2, 256)), (1, 9, Fraction(22, 1024)), (4, 4, 1), (0, 0, 1),
    (2, 5, Fraction(2 * (1 + 7 + 21), 128)), (0, 1, 1), (0, 6, Fraction(2, 64)),
])
def test_mcnemar_exact_hand_computed(b, c, p):
    assert paired.mcnemar_exact(b, c) == pytest.approx(float(p), rel=1e-12, abs=0)


def test_mcnemar_refuses_negative_counts():
    with pytest.raises(JNDPatchError, match="discordant"):
        paired.mcnemar_exact(-1, 3)


@pytest.mark.parametrize(("m", "need"), [(5, None), (6, 6), (7, 7), (9, 7), (10, 8), (20, 10)])
def test_smallest_significant_difference(m, need):
    # m = 9: b = 1, c = 8 gives 2 * 10/512 = 0.039; m = 20: 5 vs 15 gives 2 * 21700/2^20 = 0.041, 6 vs 14 0.115
    assert paired.smallest_significant_difference(m) == need


# ---- Newcombe's interval --------------------------------------------------------------------
def wilson_roots(k: int, n: int, z: float = Z) -> tuple[float, float]:
    """Wilson's limits as the roots of (k/n - pi)^2 = z^2 pi (1 - pi) / n (independent of tables' closed form)."""
    qa, qb, qc = n + z * z, -(2 * k + z * z), k * k / n
    disc = math.sqrt(qb * qb - 4 * qa * qc)
    return (-qb - disc) / (2 * qa), (-qb + disc) / (2 * qa)


def newcombe_reference(a: int, b: int, c: int, d: int) -> tuple[float, float]:
    """Method 10 from its definition, written out separately."""
    n = a + b + c + d
    p1, p2 = (a + b) / n, (a + c) / n
    l1, u1 = wilson_roots(a + b, n)
    l2, u2 = wilson_roots(a + c, n)
    e, f, g, h = a + b, c + d, a + c, b + d
    if 0 in (e, f, g, h):
        phi = 0.0
    else:
        cross = a * d - b * c
        cross = cross - n / 2 if cross > n / 2 else (0 if 0 <= cross <= n / 2 else cross)
        phi = cross / math.sqrt(e * f * g * h)
    lo = (p1 - p2) - math.sqrt((p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2)
    hi = (p1 - p2) + math.sqrt((u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2)
    return max(-1.0, lo), min(1.0, hi)


def test_phi_hand_computed():
    assert paired.paired_phi(5, 0, 0, 5) == pytest.approx((25 - 5) / 25)  # corrected: ad - bc - n/2
    assert paired.paired_phi(3, 1, 1, 3) == pytest.approx((8 - 4) / 16)
    assert paired.paired_phi(2, 1, 1, 2) == 0.0  # 0 <= ad - bc <= n/2
    assert paired.paired_phi(36, 12, 2, 0) == pytest.approx(-24 / math.sqrt(48 * 2 * 38 * 12))  # negative: as is
    assert paired.paired_phi(0, 5, 5, 0) == pytest.approx(-1.0)  # all discordant, both ways
    assert paired.paired_phi(0, 10, 0, 0) == 0.0 and paired.paired_phi(0, 0, 0, 10) == 0.0  # undefined -> 0


def test_newcombe_matches_its_definition_on_every_small_table():
    tables_ = [t for n in range(1, 9) for t in itertools.product(range(n + 1), repeat=4) if sum(t) == n]
    tables_ += [(36, 12, 2, 0), (263, 15, 3, 0), (59, 6, 16, 80), (1, 1, 7, 12)]
    for t in tables_:
        got = paired.newcombe_interval(*t)
        assert got == pytest.approx(newcombe_reference(*t), abs=1e-9), t
        a, b, c, d = t
        diff = (b - c) / sum(t)
        assert -1.0 <= got[0] <= diff + 1e-12 and diff - 1e-12 <= got[1] <= 1.0, t
        swapped = paired.newcombe_interval(a, c, b, d)  # the other row first: the interval flips sign
        assert swapped == pytest.approx((-got[1], -got[0]), abs=1e-12), t


def test_newcombe_worked_value():
    # (36, 12, 2, 0): p1 = 0.96, p2 = 0.76, phi < 0 (uncorrected); computed from the definition by hand
    lo, hi = paired.newcombe_interval(36, 12, 2, 0)
    assert (round(lo, 4), round(hi, 4)) == (0.0569, 0.3404)


def test_newcombe_degenerate_tables():
    u0 = Z * Z / (10 + Z * Z)  # Wilson upper limit of 0/10 (lower limit of 10/10 is 1 - u0)
    half = Z * math.sqrt(0.25 / 10 + Z * Z / 400) / (1 + Z * Z / 10)  # Wilson half-width at 5/10
    # no discordant pairs, all fail / all succeed: phi undefined -> 0, +-u0
    assert paired.newcombe_interval(0, 0, 0, 10) == pytest.approx((-u0, u0))
    assert paired.newcombe_interval(10, 0, 0, 0) == pytest.approx((-u0, u0))
    assert u0 == pytest.approx(0.27754, abs=1e-5)
    # no discordant pairs, 5 both / 5 neither: phi = 0.8, width half * sqrt(2 - 1.6), not zero
    assert paired.newcombe_interval(5, 0, 0, 5) == pytest.approx((-half * math.sqrt(0.4), half * math.sqrt(0.4)))
    assert half * math.sqrt(0.4) == pytest.approx(0.16660, abs=1e-5)
    # all pairs discordant one way: difference 1, upper limit 1, lower 1 - sqrt(2) u0
    assert paired.newcombe_interval(0, 10, 0, 0) == pytest.approx((1 - math.sqrt(2) * u0, 1.0))
    # all discordant, both ways: phi = -1, the two half-widths add
    assert paired.newcombe_interval(0, 5, 5, 0) == pytest.approx((-2 * half, 2 * half))
    assert all(math.isnan(v) for v in paired.newcombe_interval(0, 0, 0, 0))


def test_row_interval_is_tables_wilson():
    # 0/4: [0, z^2 / (4 + z^2)] by hand
    assert tables.wilson_interval(0, 4) == pytest.approx((0.0, 100 * Z * Z / (4 + Z * Z)))
    assert tables.wilson_interval(7, 10) == pytest.approx(tuple(100 * v for v in wilson_roots(7, 10)))


# ---- pairing --------------------------------------------------------------------------------
V = RowKey("m", "none", 0.0, "-", "B")
J = RowKey("m", "budgeted", 0.875, "jnd", "R")


def test_pair_reports_missing_episodes_both_ways():
    recs = row("none", 0.0, "-", [1] * 9, eps=EPISODES[:9]) + row("budgeted", 0.875, "jnd", [1, 0, 1], eps=[
        EPISODES[0], EPISODES[1], EPISODES[9]])
    p = paired.pair(recs, J, V)
    assert p.episodes == (EPISODES[0], EPISODES[1]) and p.n == 2
    assert p.missing_from_b == (EPISODES[9],)  # J has it, vanilla does not
    assert p.missing_from_a == tuple(EPISODES[2:9])
    assert p.missing == tuple(sorted(EPISODES[2:]))
    assert p.table == (1, 0, 1, 0)


def test_interrupted_duplicates_and_errors():
    recs = row("none", 0.0, "-", [1] * 10)
    recs[3]["interrupted"] = True  # left out: the episode becomes unpaired, not a failure
    j = row("budgeted", 0.875, "jnd", [1] * 10)
    j[0]["error"], j[0]["success"] = "boom", False  # as run.py writes it
    j[1]["error"] = "boom"  # even if a record said success, an error is a failure
    old = rec("budgeted", 0.875, "jnd", EPISODES[2], False, key_tag="-old-estimator", time_ns=0)
    recs += j + [old]
    e = paired.row_episodes(recs, J)
    assert e.n == 10 and e.successes == 8 and e.duplicates == (EPISODES[2],)
    assert e.records[EPISODES[2]]["time_ns"] == 1  # the newest of the duplicates
    assert paired.row_episodes(recs, V).interrupted == 1
    # the newest record of an episode interrupted: the episode is out, not the older record of another key
    # in its place (the first version dropped interrupted records before choosing the newest, so the old
    # success counted and no duplicate was reported)
    late = rec("budgeted", 0.875, "jnd", EPISODES[4], True, key_tag="-old-estimator", time_ns=0)
    cut = rec("budgeted", 0.875, "jnd", EPISODES[4], True, key_tag="-new-estimator", time_ns=5, interrupted=True)
    e2 = paired.row_episodes([*recs, late, cut], J)
    assert EPISODES[4] not in e2.records and e2.interrupted == 1 and EPISODES[4] in e2.duplicates
    assert e2.n == 9
    p = paired.pair(recs, J, V)
    assert p.n == 9 and p.missing_from_b == (EPISODES[3],) and p.missing_from_a == ()
    c = paired.compare(p)
    assert (c.a_only, c.b_only, c.n) == (0, 2, 9) and c.difference == pytest.approx(-2 / 9)


def test_row_numbers_agree_with_tables_summarize():
    recs = row("none", 0.0, "-", [1, 0, 1, 1, 0, 1, 1, 1, 0, 1], latency=20.0, rel=1.0, ach=0.0)
    recs += row("budgeted", 0.875, "jnd", [1, 1, 0, 1, 0, 1, 1, 1, 1, 1], latency=12.0, rel=0.3, ach=0.8)
    recs[-1]["error"], recs[-1]["success"] = "boom", False
    recs[0]["interrupted"] = True
    # an older record of another key (an earlier estimator file) for one episode: both pages count the
    # newest only (tables.summarize counted both before it shared records.newest_per_episode)
    recs.append(rec("budgeted", 0.875, "jnd", EPISODES[1], False, key_tag="-old-estimator", time_ns=0, rel=0.3,
                    ach=0.8, latency=12.0))
    rows = paired.group_rows(recs)
    assert sum(s["episodes"]["libero_spatial"] for s in tables.summarize(recs) if s["policy"] == "budgeted") == 10
    for s in tables.summarize(recs):
        e = rows[RowKey(s["model"], s["policy"], s["ratio"], s["ranker"], s["row_id"])]
        assert (e.successes, e.n) == (s["successes"], sum(s["episodes"].values()))
        assert paired._per_query(e, "relative_flops") == pytest.approx(s["relative_flops"])
        assert paired._per_query(e, "achieved") == pytest.approx(s["achieved_ratio"])
        assert paired._per_query(e, "latency_ms") == pytest.approx(s["latency_ms"])
        assert tables.wilson_interval(e.successes, e.n) == s["ci95"]


def test_load_merges_directories_newest_wins(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    records.append_record(records.shard_file(a, (0, 1)), rec("none", 0.0, "-", EPISODES[0], False, time_ns=1))
    records.append_record(records.shard_file(a, (0, 1)), rec("none", 0.0, "-", EPISODES[0], True, time_ns=3))
    records.append_record(records.shard_file(b, (0, 1)), rec("none", 0.0, "-", EPISODES[0], False, time_ns=2))
    records.append_record(records.shard_file(b, (0, 1)), rec("none", 0.0, "-", EPISODES[1], True, time_ns=2))
    got = {paired.episode(r): r["success"] for r in paired.load([a, b])}
    assert got == {EPISODES[0]: True, EPISODES[1]: True}
    with pytest.raises(JNDPatchError, match="no episodes"):
        paired.load([tmp_path / "empty"])


# ---- the page -------------------------------------------------------------------------------
VAN = [0, 0, 1, 1, 1, 1, 1, 1, 1, 1]  # 8/10
JND = [1, 1, 1, 1, 1, 1, 1, 1, 1, 0]  # 9/10: vs vanilla b = 2 (eps 0, 1), c = 1 (ep 9)
VLA = [1, 0, 1, 1, 1, 1, 1, 1, 0, 0]  # 7/10: the best proxy; jnd vs it: b = 2 (eps 1, 8), c = 0
RND = [0, 0, 0, 0, 0, 1, 1, 1, 1, 1]  # 5/10


def page_records() -> list[dict]:
    return (row("budgeted", 0.875, "random", RND) + row("budgeted", 0.875, "jnd", JND)
            + row("budgeted", 0.875, "vla_cache", VLA) + row("none", 0.0, "-", VAN)
            + row("budgeted", 0.5, "jnd", [1] * 9, eps=EPISODES[:9]))


def cells(text: str, label: str) -> list[str]:
    line = next(ln for ln in text.splitlines() if ln.startswith(f"| {label} |"))
    return [c.strip() for c in line.strip("|").split("|")]


def test_page_rows_cells_and_order():
    text, warns = paired.closed_loop_markdown(page_records())
    main = text.split("`jnd` against every proxy", 1)[0]  # the main table (the every-proxy one follows)
    labels = [ln.split("|")[1].strip() for ln in main.splitlines() if ln.startswith("| ") and "---" not in ln][1:]
    assert labels == ["vanilla", "budgeted_0.5_jnd", "budgeted_0.875_jnd", "budgeted_0.875_random",
                      "budgeted_0.875_vla_cache"]
    j = cells(text, "budgeted_0.875_jnd")
    a, b, c, d = 7, 2, 1, 0  # jnd vs vanilla: both 7, jnd only 2, vanilla only 1, neither 0
    lo, hi = paired.newcombe_interval(a, b, c, d)
    w = tables.wilson_interval(9, 10)
    assert j[1] == "9/10 (90.0%)" and j[2] == f"{w[0]:.1f}-{w[1]:.1f}"
    wall = statistics.median(12.0 + task for _, task, _ in EPISODES)  # seconds per episode
    assert j[3:8] == ["50.0", "87.5", "11.0", f"{wall:.1f}", "0"]
    assert j[8:12] == ["2 / 1", "1", f"+10.0 [{100 * lo:+.1f}, {100 * hi:+.1f}]", "10"]  # p = 2 * 4/8 -> 1
    lo, hi = paired.newcombe_interval(7, 2, 0, 1)  # jnd vs vla_cache
    assert j[12:] == ["budgeted_0.875_vla_cache", "2 / 0", "0.5", f"+20.0 [{100 * lo:+.1f}, {100 * hi:+.1f}]", "10"]
    assert cells(text, "vanilla")[8:] == ["--"] * 9
    assert cells(text, "budgeted_0.875_random")[12:] == ["--"] * 5  # proxies are not compared with a proxy
    # the row with an episode missing: named, counted, and paired on the 9 left
    short = cells(text, "budgeted_0.5_jnd")
    assert short[11] == "9" and short[12] == "--"
    assert any("1 episode(s) of vanilla missing from budgeted_0.5_jnd" in w and "libero_spatial/4/1" in w
               for w in warns)
    assert "- warning: budgeted_0.5_jnd vs vanilla: 1 episode(s)" in text
    assert any("budgeted_0.5_jnd: no other ranker" in w for w in warns)
    assert "post hoc" in text and "McNemar" in text and "Newcombe (1998, method 10" in text
    assert "Wilson" in text and "not evidence that the settings are equal" in text
    assert "6 episodes" in text and "10 of 20" in text and "60.0 percentage points" in text  # 600 / 10 paired


def table_line(text: str, proxy: str) -> list[str]:
    """The every-proxy table's line for ``proxy``."""
    table = text.split("`jnd` against every proxy", 1)[1].split("How to read", 1)[0]
    return [c.strip() for c in next(ln for ln in table.splitlines() if f"| {proxy} |" in ln).strip("|").split("|")]


def test_every_proxy_table_compares_jnd_with_each_ranker_on_shared_episodes():
    text, _ = paired.closed_loop_markdown(page_records())
    table = text.split("`jnd` against every proxy", 1)[1].split("How to read", 1)[0]
    lines = [ln.split(" | ") for ln in table.splitlines() if ln.startswith("| budgeted")]
    assert [(ln[0], ln[1]) for ln in lines] == [("| budgeted_0.875_jnd", "budgeted_0.875_random"),
                                               ("| budgeted_0.875_jnd", "budgeted_0.875_vla_cache")]
    best = cells(text, "budgeted_0.875_jnd")[13:]  # the best-proxy column: the vla_cache line's numbers
    assert lines[1][3:] == [*best[:3], best[3] + " |"]
    assert "budgeted_0.5_jnd" not in table  # no proxy at that ratio: no line
    # an episode the (not best) random row lacks: warned about once, paired on the 9 left
    recs = [r for r in page_records() if not (r["ranker"] == "random" and r["task_id"] == 4 and r["trial"] == 1)]
    text, warns = paired.closed_loop_markdown(recs)
    gap = [w for w in warns if "budgeted_0.875_jnd vs budgeted_0.875_random" in w]
    assert len(gap) == 1 and "libero_spatial/4/1" in gap[0]
    assert table_line(text, "budgeted_0.875_random")[-1] == "9"


def test_best_proxy_is_highest_success_and_matched_on_options():
    recs = page_records()
    rows = paired.group_rows(recs)
    assert paired.best_proxy(rows, J) == RowKey("m", "budgeted", 0.875, "vla_cache", "R")
    other = row("budgeted", 0.875, "attention", [1] * 10, row_id="R2")
    for r in other:
        r["setting"] = {"seed": 7, "options": {"k_stable": "150"}}  # other patch options: not a proxy of this row
    assert paired.best_proxy(paired.group_rows(recs + other), J) == RowKey("m", "budgeted", 0.875, "vla_cache", "R")
    other = row("budgeted", 0.875, "attention", [1] * 10, row_id="R2")  # same options, other row id: a proxy
    assert paired.best_proxy(paired.group_rows(recs + other), J) == RowKey("m", "budgeted", 0.875, "attention", "R2")
    assert paired.vanilla_for(rows, J) == V
    seed = row("budgeted", 0.875, "jnd", JND, base_id="B9", row_id="R9")  # other seed: no vanilla to pair with
    assert paired.vanilla_for(paired.group_rows(recs + seed), RowKey("m", "budgeted", 0.875, "jnd", "R9")) is None


def test_models_are_compared_episode_by_episode_on_the_settings_both_ran():
    # a policy ("m") and its fine-tuned successor ("n"): vanilla against vanilla, and a shared setting
    old = row("none", 0, "-", [1, 1, 0, 0, 0, 0, 0, 1, 0, 0])
    new = row("none", 0, "-", [1, 1, 1, 1, 1, 0, 0, 0, 0, 1], model="n", base_id="N")
    new_j = row("budgeted", 0.875, "jnd", [1, 0, 0, 0, 0, 0, 0, 0, 0, 1], model="n", base_id="N", row_id="S")
    old_j = row("budgeted", 0.875, "jnd", [0] * 9, eps=EPISODES[:9])  # one episode short
    only_old = row("budgeted", 0.875, "random", [0] * 10)
    text, warns = paired.closed_loop_markdown(old + new + new_j + old_j + only_old)
    table = text.split("## Models against each other", 1)[1]
    lines = {ln.split("|")[1].strip(): [c.strip() for c in ln.strip("|").split("|")] for ln in table.splitlines()
             if ln.startswith("| ") and "---" not in ln and "Setting" not in ln}
    assert set(lines) == {"vanilla", "budgeted_0.875_jnd"}  # random: only m ran it
    lo, hi = paired.newcombe_interval(2, 4, 1, 3)  # both 2, only n 4, only m 1, neither 3
    assert lines["vanilla"][1:] == ["n", "m", "6/10", "3/10", "4 / 1", f"{paired.mcnemar_exact(4, 1):.2g}",
                                    f"+30.0 [{100 * lo:+.1f}, {100 * hi:+.1f}]", "10"]
    assert lines["budgeted_0.875_jnd"][-4:-2] == ["1 / 0", "1"] and lines["budgeted_0.875_jnd"][-1] == "9"
    assert any("n: budgeted_0.875_jnd vs m: budgeted_0.875_jnd: 1 episode(s)" in w and "libero_spatial/4/1" in w
               for w in warns)
    assert "## Models against each other" not in paired.closed_loop_markdown(old + old_j)[0]  # one model: no table


def test_models_pair_rows_by_their_patch_options():
    # both models ran jnd with two option sets; the row ids differ between models (weights digests), so
    # the rows pair by options (the first version paired by row id only: the rows were left out without
    # a word, and a model with one option set paired all of the other's rows with it)
    def opts(recs, **options):
        for r in recs:
            r["setting"]["options"] = {k: str(v) for k, v in options.items()}
        return recs

    recs = row("none", 0, "-", [1] * 10) + row("none", 0, "-", [1] * 10, model="n", base_id="N")
    recs += row("budgeted", 0.875, "jnd", [1] * 10, row_id="P")
    recs += opts(row("budgeted", 0.875, "jnd", [0] * 10, row_id="Q"), per_view_budget=True)
    recs += row("budgeted", 0.875, "jnd", [1] * 5 + [0] * 5, model="n", base_id="N", row_id="S")
    recs += opts(row("budgeted", 0.875, "jnd", [0] * 5 + [1] * 5, model="n", base_id="N", row_id="T"),
                 per_view_budget=True)
    recs += opts(row("budgeted", 0.875, "random", [1] * 10, model="n", base_id="N", row_id="U"), fast=1)
    recs += row("budgeted", 0.875, "random", [1] * 10, row_id="V")
    text, warns = paired.closed_loop_markdown(recs)
    table = text.split("## Models against each other", 1)[1]
    got = {ln.split("|")[1].strip(): [c.strip() for c in ln.strip("|").split("|")] for ln in table.splitlines()
           if ln.startswith("| budgeted")}
    assert got["budgeted_0.875_jnd [S]"][3:5] == ["5/10", "10/10"]  # against m's row without options
    assert got["budgeted_0.875_jnd [T]"][3:5] == ["5/10", "0/10"]  # against m's per-view row
    assert "budgeted_0.875_random" not in got
    assert any("n: budgeted_0.875_random not compared with m" in w for w in warns)


def test_rows_from_several_cpu_models_are_warned_about():
    recs = page_records()
    assert not any("CPU models" in w for w in paired.closed_loop_markdown(recs)[1])  # no cpu named: no warning
    for i, r in enumerate(recs):
        r["cpu"] = "Xeon" if i % 3 else "EPYC"
    text, warns = paired.closed_loop_markdown(recs)
    assert any("records of 2 CPU models (EPYC, Xeon)" in w for w in warns) and "2 CPU models" in text


def test_page_does_not_depend_on_record_order():
    recs = page_records()
    first, _ = paired.closed_loop_markdown(recs)
    random.Random(0).shuffle(recs)
    assert paired.closed_loop_markdown(recs)[0] == first


# ---- the CLI --------------------------------------------------------------------------------
def test_cli_writes_the_same_page_twice(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(pages, "commit", lambda: "abc123")
    recs = page_records()
    for i, r in enumerate(recs):  # two rollout directories, one of them sharded
        d = tmp_path / ("a" if r["ranker"] in ("-", "jnd") else "b")
        records.append_record(records.shard_file(d, (i % 2, 2) if d.name == "b" else (0, 1)), r)
    page = tmp_path / "docs" / "closed-loop.md"
    argv = ["--out", str(tmp_path / "a"), "--out", str(tmp_path / "b"), "--markdown", str(page), "--title", "T"]
    assert paired.main(argv) == 0
    first = page.read_text()
    printed = capsys.readouterr().out
    assert first in printed and first.startswith("# T\n")
    assert "python -m jnd_patch.libero.paired --out a --out b" in first and str(tmp_path) not in first
    assert paired.closed_loop_markdown(recs)[0].strip() in first  # the body is the records' page
    assert paired.main(argv) == 0
    assert page.read_text() == first
    monkeypatch.setattr(pages, "commit", lambda: "other")  # another commit changes the header only
    paired.main(argv)
    second = page.read_text()
    assert second != first and second.split("do not edit it by hand")[1] == first.split("do not edit it by hand")[1]
    records.append_record(records.shard_file(tmp_path / "a", (0, 1)),
                          rec("none", 0.0, "-", EPISODES[0], True, time_ns=5))  # a rerun vanilla episode
    paired.main(argv)
    assert page.read_text().split("do not edit it by hand")[1] != first.split("do not edit it by hand")[1]


def test_cli_warns_about_a_missing_shard_and_refuses_an_empty_dir(tmp_path, capsys):
    records.append_record(records.shard_file(tmp_path / "a", (1, 2)), rec("none", 0.0, "-", EPISODES[0], True))
    assert paired.main(["--out", str(tmp_path / "a")]) == 0
    assert "episodes.shard0of2.jsonl is missing" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        paired.main(["--out", str(tmp_path / "nothing")])
    assert exc.value.code == 2 and "no episodes" in capsys.readouterr().err

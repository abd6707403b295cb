"""LIBERO rollouts: the evaluation protocol, the episode loop, records, tables, refusals, and one
short real episode in the simulator through the rollout script's own code path."""

from __future__ import annotations

import importlib.util
import itertools
import json
import math
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import jnd_patch
from jnd_patch import JNDPatchError, viz
from jnd_patch.families.loading import load_policy
from jnd_patch.libero import protocol, records, tables
from jnd_patch.libero.config import RolloutConfig, Setting, check_config, expand, parse_options
from jnd_patch.libero.episode import Observation, run_episode
from jnd_patch.libero.run import Rollout, _StopRun, merge_results, run_rollouts

ROOT = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location("libero_rollout", ROOT / "examples" / "libero_rollout.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# ---- protocol -------------------------------------------------------------------------------
def test_gripper_post_processing():
    chunk = np.array([[0.1, 0.2, 0.3, 0.4, 0.5, 0.6, g] for g in (0.0, 0.2, 0.5, 0.9, 1.0)])
    out = protocol.postprocess_gripper(chunk)
    assert out[:, -1].tolist() == [1.0, 1.0, 0.0, -1.0, -1.0]  # model 0 = close -> LIBERO +1 = close
    assert np.array_equal(out[:, :6], chunk[:, :6]) and chunk[0, -1] == 0.0  # only the gripper, on a copy
    assert protocol.postprocess_gripper(chunk[3]).shape == (7,)
    with pytest.raises(JNDPatchError, match="action"):
        protocol.postprocess_gripper(np.zeros(6))


def test_image_pipeline_rotates_resizes_and_crops():
    raw = np.zeros((256, 256, 3), np.uint8)
    raw[:64, :64] = (255, 0, 0)  # top-left red
    out = protocol.preprocess_image(raw)
    assert out.shape == (224, 224, 3) and out.dtype == np.uint8
    assert out[-20:, -20:, 0].mean() > 200 and out[:20, :20, 0].mean() < 30  # now bottom-right
    assert np.array_equal(protocol.rotate_180(raw), raw[::-1, ::-1])


def test_center_crop_keeps_the_central_90_percent():
    img = np.full((224, 224, 3), 255, np.uint8)
    assert np.array_equal(protocol.center_crop(img, crop_scale=1.0), img)  # the full box is the identity
    ramp = np.tile(np.arange(224, dtype=np.uint8)[None, :, None], (224, 1, 3))
    assert np.array_equal(protocol.center_crop(ramp, crop_scale=1.0), ramp)
    margin = (224 - 224 * math.sqrt(0.9)) / 2  # ~5.7 px cut on each side
    thin, wide = img.copy(), img.copy()
    for a, width in ((thin, int(margin) - 1), (wide, int(margin) + 3)):
        a[:width], a[-width:], a[:, :width], a[:, -width:] = 0, 0, 0, 0
    assert protocol.center_crop(thin).min() == 255  # a border inside the margin disappears
    cropped = protocol.center_crop(wide)
    assert cropped[0].max() < 255 and cropped[112, 112].min() == 255
    assert np.array_equal(cropped, cropped[::-1, ::-1])  # centred: symmetric in, symmetric out


def test_jpeg_round_trip_is_close_on_a_smooth_image():
    y, x = np.mgrid[0:224, 0:224]
    img = np.stack([x, y, (x + y) // 2], -1).astype(np.uint8)
    back = protocol.jpeg_round_trip(img)
    assert back.shape == img.shape and 0 < np.abs(back.astype(int) - img).mean() < 2


def test_proprio_and_axis_angle():
    assert np.allclose(protocol.quat_to_axis_angle([0, 0, 0, 1]), 0)
    s = math.sin(math.pi / 4)
    assert np.allclose(protocol.quat_to_axis_angle([0, 0, s, s]), [0, 0, math.pi / 2])
    obs = {"robot0_eef_pos": [1, 2, 3], "robot0_eef_quat": [0, 0, s, s], "robot0_gripper_qpos": [0.04, -0.04]}
    assert np.allclose(protocol.proprio_state(obs), [1, 2, 3, 0, 0, math.pi / 2, 0.04, -0.04])


def test_unknown_suite_is_refused():
    with pytest.raises(JNDPatchError, match="unknown LIBERO suite 'libero_nope'"):
        protocol.suite_spec("libero_nope")


# ---- the episode loop on a scripted stand-in environment ------------------------------------
class FakeEnv:
    """Returns a static scene (a moving square in the wrist view); done after ``done_at`` policy steps."""

    def __init__(self, done_at: int | None = None) -> None:
        rng = np.random.default_rng(0)
        self.scene = rng.integers(0, 255, (256, 256, 3), dtype=np.uint8)
        self.actions: list[list[float]] = []
        self.done_at = done_at

    def obs(self) -> dict:
        wrist = self.scene.copy()
        t = len(self.actions)
        wrist[100:140, 10 + 4 * t: 50 + 4 * t] = 255
        return {"agentview_image": self.scene, "robot0_eye_in_hand_image": wrist,
                "robot0_eef_pos": np.array([0.1, 0.2, 0.3]) + 0.01 * t, "robot0_eef_quat": np.array([0, 0, 0, 1.0]),
                "robot0_gripper_qpos": np.array([0.04, -0.04])}

    def step(self, action):
        self.actions.append(list(action))
        policy_steps = len(self.actions) - protocol.WAIT_STEPS
        return self.obs(), 0.0, self.done_at is not None and policy_steps >= self.done_at, {}


class FakeTask:
    name, instruction, max_steps = "fake", "put the bowl on the plate", 220

    def __init__(self, done_at: int | None = None, task_id: int = 0, suite: str = "libero_spatial",
                 num_trials: int = 50) -> None:
        self._env = FakeEnv(done_at)
        self.closed = 0
        self.suite, self.task_id, self.num_trials = suite, task_id, num_trials
        self.sent: dict[int, list[list[list[float]]]] = {}  # trial -> the actions of each episode

    def env(self) -> FakeEnv:
        return self._env

    def reset(self, trial: int) -> dict:
        self._env.actions = []
        self.sent.setdefault(trial, []).append(self._env.actions)
        return self._env.obs()

    def close(self) -> None:
        self.closed += 1


def _recording(policy):
    outputs = []
    predict = policy.predict

    def wrapped(images, instruction, proprio):
        out = predict(images, instruction, proprio)
        outputs.append(out)
        return out

    policy.predict = wrapped
    return outputs


def test_episode_loop_oft_chunks_proprio_and_gripper():
    policy = load_policy("tiny-oft")
    outputs, seen = _recording(policy), []
    task = FakeTask()
    result = run_episode(policy, task, 0, max_steps=20, on_query=seen.append)
    sent = np.array(task.env().actions)
    assert np.array_equal(sent[: protocol.WAIT_STEPS], np.tile(protocol.DUMMY_ACTION, (protocol.WAIT_STEPS, 1)))
    assert result.steps == 20 and len(result.queries) == 3 and not result.success  # one query per 8-action chunk
    expected = protocol.postprocess_gripper(np.concatenate(outputs))[:20]
    assert np.allclose(sent[protocol.WAIT_STEPS:], expected)
    assert [o.step for o in seen] == [0, 8, 16]
    assert all(isinstance(o, Observation) and len(o.images) == 2 for o in seen)
    assert all(im.shape == (224, 224, 3) and im.dtype == np.uint8 for o in seen for im in o.images)
    assert np.array_equal(seen[0].images[0], protocol.preprocess_image(task.env().scene))
    assert seen[1].proprio.shape == (8,) and not np.allclose(seen[0].proprio, seen[1].proprio)
    assert result.queries[0].relative_flops == 1.0 and result.timing == "wall_clock"


def test_episode_loop_with_patch_and_success():
    policy = load_policy("tiny")
    task = FakeTask(done_at=5)
    seen: list[Observation] = []
    with jnd_patch.apply(policy.model, None, policy="strict_guarded", ratio=0.6, ranker="vla_cache") as handle:
        result = run_episode(policy, task, 0, handle=handle, on_query=seen.append)
    assert result.success and result.steps == 5 and len(result.queries) == 5
    assert seen[0].proprio is None and len(seen[0].images) == 1
    first, later = result.queries[0], result.queries[1:]
    assert first.relative_flops == 1.0 and first.achieved == 0.0  # no previous step yet
    assert all(q.relative_flops < 1.0 and q.achieved == pytest.approx(round(0.6 * 256) / 256) for q in later)
    vanilla = policy.vanilla_prefill_flops(task.instruction)
    assert all(q.flops == pytest.approx(q.relative_flops * vanilla) for q in result.queries)


def test_each_episode_reseeds_the_random_ranker():
    """Episodes draw their own random order: another episode seed, another selection."""
    policy = load_policy("tiny")
    picks = []
    with jnd_patch.apply(policy.model, None, policy="strict_guarded", ratio=0.6, ranker="random") as handle:
        for seed in (1, 2, 1):
            run_episode(policy, FakeTask(), 0, handle=handle, max_steps=2, seed=seed)
            picks.append(handle.last_step.selected)
    assert torch.equal(picks[0], picks[2]) and not torch.equal(picks[0], picks[1])


# ---- records, sharding, tables ---------------------------------------------------------------
def test_shards_partition_the_pairs():
    assert records.parse_shard("1/4") == (1, 4)
    assert records.parse_shard(None, env={"WORLD_SIZE": "8", "RANK": "3"}) == (3, 8)  # accelerate launch
    assert records.parse_shard(None, env={}) == (0, 1)
    for bad in ("4/4", "x", "1/0"):
        with pytest.raises(JNDPatchError, match="--shard"):
            records.parse_shard(bad)
    eps = [(task, trial) for task in range(10) for trial in range(7)]
    owners = [[e for e in eps if records.owns(e, (s, 3))] for s in range(3)]
    assert sorted(sum(owners, [])) == eps and all(20 <= len(o) <= 27 for o in owners)
    for task in range(10):  # within a task the shards' shares differ by one episode at most
        shares = [sum(e[0] == task for e in o) for o in owners]
        assert max(shares) - min(shares) <= 1
    # a run's shard is the episode's, not its position in the run's list: 5 trials and then 10, or tasks
    # 5-9 alone, never move an episode to the other shard, and each run's shards split its episodes
    # (the first version numbered the list: with 5 trials task 1 trial 1 went to shard 0, with 10 to 1)
    from jnd_patch.libero.run import shard_episodes

    tasks = [SimpleNamespace(task_id=i) for i in range(10)]
    owner = {}
    for trials, ids in ((5, range(10)), (10, range(10)), (10, range(5, 10)), (3, [3, 4])):
        run = [[(t.task_id, trial) for t, trial in shard_episodes([tasks[i] for i in ids], trials, (s, 2))]
               for s in range(2)]
        assert sorted(run[0] + run[1]) == [(i, trial) for i in ids for trial in range(trials)]
        for s, mine in enumerate(run):
            assert all(owner.setdefault(e, s) == s for e in mine)


def test_a_sharded_checkpoint_retrained_in_place_gets_a_new_weights_digest(tmp_path):
    """The index of a sharded checkpoint is the same after the same architecture is retrained; the
    digest covers the shards it names (the first version hashed the index alone, so a retrained
    sharded policy resumed the old one's records)."""
    index = {"metadata": {"total_size": 8}, "weight_map": {"a": "model-1.safetensors", "b": "model-2.safetensors"}}
    (tmp_path / records.SHARD_INDEX).write_text(json.dumps(index))
    (tmp_path / "model-1.safetensors").write_bytes(b"1234")
    (tmp_path / "model-2.safetensors").write_bytes(b"5678")
    before = records.weights_digest(str(tmp_path))
    (tmp_path / "model-2.safetensors").write_bytes(b"5679")  # retrained: same names and sizes
    assert records.weights_digest(str(tmp_path)) not in (None, before)
    assert records.weights_digest(str(tmp_path / "absent")) is None and records.weights_digest("org/hub-id") is None
    (tmp_path / "model-2.safetensors").unlink()
    with pytest.raises(JNDPatchError, match="cannot read .*model-2.safetensors"):
        records.weights_digest(str(tmp_path))
    (tmp_path / records.SHARD_INDEX).write_text("[]")
    with pytest.raises(JNDPatchError, match="not a safetensors shard index"):
        records.weights_digest(str(tmp_path))


def test_records_resume_and_survive_a_torn_line(tmp_path):
    path = records.shard_file(tmp_path, (0, 2))
    records.append_record(path, {"key": "a", "v": 1})
    records.append_record(path, {"key": "b", "v": 1})
    records.append_record(records.shard_file(tmp_path, (1, 2)), {"key": "a", "v": 2})  # a retried episode
    records.append_record(records.shard_file(tmp_path, (0, 1)), {"key": "b", "v": 3})  # unsharded --retry-errors
    with open(path, "a") as f:
        f.write('{"key": "c", "v"')  # killed mid-write
    with pytest.warns(UserWarning, match="unreadable line"):
        got = {r["key"]: r["v"] for r in records.read_records(tmp_path)}
    assert got == {"a": 2, "b": 3}  # the newest record wins, whatever file name sorts first


_TRIALS = itertools.count()  # every synthetic record its own episode (a row keeps one record per episode)


def _record(policy, ratio, ranker, suite, success, latency, rel, achieved=0.0, chunk=1, error=None, task_id=0):
    return {"key": f"{policy}{ratio}{ranker}{suite}{success}{latency}", "model": "tiny", "family": "openvla",
            "task_id": task_id, "trial": next(_TRIALS),
            "random_weights": True, "policy": policy, "ratio": ratio, "ranker": ranker, "suite": suite,
            "success": success, "error": error, "latency_ms": latency, "flops": [2e12 * r for r in rel],
            "relative_flops": rel, "achieved": [achieved] * len(rel), "chunk": chunk, "timing": "wall_clock",
            "device": "cpu", "max_steps": None}


def test_per_task_table_when_rows_span_several_tasks():
    """Successes / episodes per (suite, task) and row; one task only: no per-task table."""
    recs = [_record("none", 0.0, "-", "libero_object", ok, [10.0], [1.0], task_id=t)
            for t, ok in [(0, True), (0, False), (3, True)]]
    recs.append(_record("budgeted", 0.875, "jnd", "libero_object", False, [5.0], [0.3], 0.875, task_id=3))
    rows = tables.summarize(recs)
    van = next(r for r in rows if r["policy"] == "none")
    assert van["tasks"] == {"libero_object/0": [1, 2], "libero_object/3": [1, 1]}
    text = tables.markdown(rows)
    assert "| Method | libero_object/0 | libero_object/3 |" in text
    assert "| 1/2 | 1/1 |" in text and "| -- | 0/1 |" in text
    assert "Per task" not in tables.markdown(tables.summarize(recs[:2]))


def test_tables_in_the_papers_layout(tmp_path):
    recs = [
        _record("none", 0.0, "-", "libero_spatial", True, [40.0, 60.0], [1.0, 1.0]),
        _record("none", 0.0, "-", "libero_object", False, [50.0], [1.0]),
        _record("strict_guarded", 0.6, "vla_cache", "libero_spatial", True, [30.0], [0.5], 0.6),
        _record("strict_guarded", 0.6, "vla_cache", "libero_object", False, [30.0], [0.5], 0.6),
        _record("strict_guarded", 0.6, "random", "libero_spatial", False, [20.0], [0.4], 0.6),
        _record("strict_guarded", 0.6, "random", "libero_spatial", True, [20.0], [0.4], 0.6, error="Boom"),
        _record("strict_guarded", 0.6, "random", "libero_object", True, [20.0], [0.4], 0.6),
    ]
    rows = {(r["policy"], r["ranker"]): r for r in tables.summarize(recs)}
    van, cache, rnd = rows[("none", "-")], rows[("strict_guarded", "vla_cache")], rows[("strict_guarded", "random")]
    assert van["success"] == {"libero_spatial": 100.0, "libero_object": 0.0} and van["accuracy"] == 50.0
    assert van["latency_ms"] == 50.0 and van["frequency_hz"] == 20.0 and van["delta_latency_ms"] is None
    assert rnd["success"]["libero_spatial"] == 50.0 and rnd["accuracy"] == 75.0 and rnd["errors"] == 1
    assert rnd["delta_accuracy"] == 25.0 and cache["delta_accuracy"] == 0.0 and rnd["delta_latency_ms"] == -30.0
    assert rnd["tflops"] == pytest.approx(0.8) and rnd["relative_flops"] == pytest.approx(0.4)
    assert rnd["achieved_ratio"] == pytest.approx(0.6)
    short = tables.row_warnings(tables.summarize(recs))  # random has 3 episodes, the others 2
    assert len(short) == 2 and all("has 2 episode(s), other rows up to 3" in w for w in short)
    text = tables.markdown(tables.summarize(recs))
    assert tables.TINY_WARNING in text and "wall clock" in text
    assert "| Method | libero_spatial/0 | libero_object/0 |" in text  # two tasks: the per-task table follows
    lines = text.split("Per task")[0].splitlines()
    header = next(line for line in lines if line.startswith("| Method"))
    assert header.split(" | ")[1:3] == ["Spatial", "Object"] and "Freq.(Hz)" in header
    first_cells = [line.split("|")[1].strip() for line in lines if line.startswith("| ")]
    assert first_cells == ["Method", "*Vanilla*", "Vanilla", "*KV cache reuse (strict_guarded), ratio = 60%*",
                           "vla_cache", "random"]


def test_one_spelling_per_model_and_estimator_path(tmp_path):
    """The records' keys name the model by its path: spellings of one path are one model (else its rows
    from two command lines never pair)."""
    keys = set()
    for model, est in (("./checkpoints/x/", "checkpoints/x//e.safetensors"),
                       ("checkpoints/x", "./checkpoints/x/e.safetensors")):
        cfg = RolloutConfig(model=model, estimator=est, out=tmp_path)
        assert (cfg.model, cfg.estimator) == ("checkpoints/x", "checkpoints/x/e.safetensors")
        keys.add(records.episode_key(model=cfg.model, suite="libero_object", task_id=0, trial=0, policy="none",
                                     ratio=0.0, ranker="-", fingerprint={"estimator": cfg.estimator}))
    assert len(keys) == 1
    assert RolloutConfig(model="openvla/openvla-7b-finetuned-{suite}").model == "openvla/openvla-7b-finetuned-{suite}"


def test_one_spelling_per_option_value(tmp_path):
    """Options enter the key as checked, not as typed: margin=1 and margin=1.0 (or compress_views (1, 0)
    and [0, 1]) are one row, while the spellings already in committed records keep their keys (use
    ``repr`` of the typed value in ``Rollout._fingerprint`` to see the first pairs split)."""
    est = tmp_path / "est.safetensors"  # only its digest is read
    jnd_patch.save_estimator(jnd_patch.JNDEstimator(jnd_patch.EstimatorConfig(dim=64, reduction=8)), est)

    def row(policy: str = "jnd_threshold", **options) -> str:
        cfg = RolloutConfig(model="tiny-oft", policies=[policy], estimator=str(est), options=options, out=tmp_path)
        return Rollout(cfg)._fingerprint("libero_object", Setting(policy, 0.6, "jnd"))[1]["options"]

    assert row(margin=1) == row(margin=1.0) == {"margin": "1.0"}
    assert row(compress_views=(1, 0)) == row(compress_views=[0, 1]) == {"compress_views": "(0, 1)"}
    assert row(margin=0.15) == {"margin": "0.15"} and row("budgeted", per_view_budget=True) == {
        "per_view_budget": "True"}
    assert row(margin=float("inf")) == {"margin": "inf"}


# ---- refusals ---------------------------------------------------------------------------------
def test_refusals_before_anything_is_loaded(capsys):
    with pytest.raises(JNDPatchError, match="needs an Action-JND estimator.*--estimator"):
        check_config(RolloutConfig(rankers=["jnd"]))
    check_config(RolloutConfig(policies=["none"], rankers=["jnd"]))  # vanilla needs no estimator
    assert _script().main(["--suite", "libero_everything", "--ranker", "random"]) == 2
    assert "unknown LIBERO suite 'libero_everything'" in capsys.readouterr().err


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is present")
def test_cuda_asked_for_but_absent():
    with pytest.raises(JNDPatchError, match="CUDA"):
        Rollout(RolloutConfig(device="cuda", rankers=["random"]))


def test_estimator_for_another_model_is_refused_with_context(tmp_path):
    est = tmp_path / "wide.safetensors"
    jnd_patch.save_estimator(jnd_patch.JNDEstimator(jnd_patch.EstimatorConfig(dim=128, reduction=8)), est)
    rollout = Rollout(RolloutConfig(model="tiny-oft", estimator=str(est), out=tmp_path))
    with pytest.raises(JNDPatchError, match=r"strict_guarded_0.6_jnd on --model tiny-oft with --estimator .*"
                                            r"wide.safetensors: estimator does not fit this model"):
        rollout.load("libero_spatial")


def test_matching_estimator_is_used_and_unknown_checkpoints_are_refused(tmp_path):
    est = tmp_path / "tiny.safetensors"
    jnd_patch.save_estimator(jnd_patch.JNDEstimator(jnd_patch.EstimatorConfig(dim=64, reduction=8)), est)
    loaded = Rollout(RolloutConfig(model="tiny", estimator=str(est), out=tmp_path)).load("libero_spatial")
    assert isinstance(loaded.estimator, jnd_patch.JNDEstimator) and loaded.random_weights
    with pytest.raises(JNDPatchError, match="unknown policy 'someone/not-a-vla'"):
        Rollout(RolloutConfig(model="someone/not-a-vla", rankers=["random"])).load("libero_spatial")


def test_model_free_checks_run_before_any_model_loads(tmp_path):
    def loader(*args, **kwargs):
        raise AssertionError("a model was loaded before the flags were checked")

    for cfg, message in [
        (RolloutConfig(rankers=["random"], ratios=[1.5]), "ratio must be in"),
        (RolloutConfig(rankers=["nope"]), "unknown ranker 'nope'"),
        (RolloutConfig(policies=["fancy"], rankers=["random"]), "unknown policy 'fancy'"),
        (RolloutConfig(rankers=["random"], options={"tau": "high", "bogus": 1}), r"unknown option\(s\) \['bogus'\]"),
        (RolloutConfig(estimator=str(tmp_path / "{suite}.safetensors")), "libero-spatial.safetensors does not exist"),
    ]:
        with pytest.raises(JNDPatchError, match=message):
            Rollout(cfg, loader)


def test_achieved_ratio_is_over_the_compressible_tokens():
    from jnd_patch.libero.metrics import query_stats

    both = jnd_patch.StepReport(1, "strict_guarded", "jnd", relative_flops=0.7, reused={2: 100, 6: 154}, num_visual=512,
                                compressible=512)
    primary = jnd_patch.StepReport(1, "budgeted", "jnd", relative_flops=0.8, pruned=154, num_visual=512,
                                   compressible=256)
    assert query_stats(both, 1.0, 1e12).achieved == pytest.approx(154 / 512)
    assert query_stats(primary, 1.0, 1e12).achieved == pytest.approx(154 / 256)  # compress_views=(0,)
    assert query_stats(None, 1.0, 1e12).achieved == 0.0


def test_a_crash_and_a_ctrl_c_are_recorded_and_the_run_goes_on(tmp_path, monkeypatch):
    rollout = Rollout(RolloutConfig(policies=["none"], out=tmp_path))
    loaded = rollout.load("libero_spatial")
    calls = iter([RuntimeError("simulator fell over"), KeyboardInterrupt()])

    def failing(*args, **kwargs):
        raise next(calls)

    monkeypatch.setattr(loaded.policy, "predict", failing)
    monkeypatch.setattr("jnd_patch.libero.run.time.sleep", lambda s: None)  # no second Ctrl-C
    task, vanilla = FakeTask(), Setting("none", 0.0, "-")
    rollout._episode(loaded, task, 0, vanilla, None)
    rollout._episode(loaded, task, 1, vanilla, None)
    recs = sorted(records.read_records(tmp_path), key=lambda r: r["trial"])
    assert [r["success"] for r in recs] == [False, False] and task.closed == 2
    assert recs[0]["error"].startswith("RuntimeError: simulator fell over") and not recs[0]["interrupted"]
    assert recs[1]["error"].startswith("KeyboardInterrupt") and recs[1]["interrupted"]
    done = {r["key"]: r for r in recs}
    assert not rollout._needed(done, task, 0, vanilla)  # a crash is a result (rerun with --retry-errors)
    assert rollout._needed(done, task, 1, vanilla)  # an interrupted episode always reruns
    (row,) = tables.summarize(recs)
    assert row["episodes"] == {"libero_spatial": 1} and row["interrupted"] == 1 and row["errors"] == 1
    assert "| Interrupted |" in tables.markdown([row])

    def ctrl_c(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(loaded.policy, "predict", ctrl_c)
    monkeypatch.setattr("jnd_patch.libero.run.time.sleep", ctrl_c)  # the second Ctrl-C within 3 s
    with pytest.raises(_StopRun):
        rollout._episode(loaded, task, 2, vanilla, None)
    assert len(records.read_records(tmp_path)) == 3


def test_settings_sweep_and_suite_templates():
    cfg = RolloutConfig(policies=["strict_guarded", "none"], ratios=[0.3, 0.6], rankers=["jnd", "random"])
    labels = [s.label for s in cfg.settings()]
    assert labels == ["vanilla", "strict_guarded_0.3_jnd", "strict_guarded_0.3_random", "strict_guarded_0.6_jnd",
                      "strict_guarded_0.6_random"]
    assert expand("openvla/openvla-7b-finetuned-{suite}", "libero_10") == "openvla/openvla-7b-finetuned-libero-10"
    assert expand(None, "libero_10") is None and expand("tiny", "libero_goal") == "tiny"


# ---- whole runs on scripted tasks ------------------------------------------------------------
def _fake_suites(monkeypatch, tasks_per_suite: int = 2, trials: int = 2) -> dict[str, list[FakeTask]]:
    """``load_tasks`` -> scripted tasks (fresh ones per call, as the real loader creates them)."""
    made: dict[str, list[FakeTask]] = {}

    def load_tasks(suite, task_ids=None):
        ids = range(tasks_per_suite) if task_ids is None else task_ids
        made[suite] = made.get(suite, []) + [FakeTask(task_id=i, suite=suite, num_trials=trials) for i in ids]
        return made[suite][-len(ids):]

    monkeypatch.setattr("jnd_patch.libero.run.load_tasks", load_tasks)
    return made


def _sent(made: dict[str, list[FakeTask]]) -> dict[tuple, list]:
    return {(t.suite, t.task_id, trial): eps for ts in made.values() for t in ts for trial, eps in t.sent.items()}


_SAME = ("key", "success", "steps", "actions_sha256", "queries", "relative_flops", "achieved", "episode_seed",
         "fingerprint")


def test_shards_and_merge_equal_one_unsharded_run(tmp_path, monkeypatch, capsys):
    base = dict(model="tiny-oft", trials=2, policies=["strict_guarded"], rankers=["random"], max_steps=16,
                progress=False)
    made = _fake_suites(monkeypatch)
    run_rollouts(RolloutConfig(out=tmp_path / "one", **base))
    one, sent_one = records.read_records(tmp_path / "one"), _sent(made)
    made.clear()
    for i in range(2):
        run_rollouts(RolloutConfig(out=tmp_path / "sharded", shard=(i, 2), **base))
    capsys.readouterr()
    rows, _ = merge_results(tmp_path / "sharded")
    assert "warning" not in capsys.readouterr().out
    sharded = records.read_records(tmp_path / "sharded")
    assert len(one) == len(sharded) == 4 and _sent(made) == sent_one  # the same actions, draw for draw
    by_key = {r["key"]: r for r in sharded}
    assert all({k: r[k] for k in _SAME} == {k: by_key[r["key"]][k] for k in _SAME} for r in one)
    numbers = ("success", "episodes", "queries", "tflops", "relative_flops", "achieved_ratio", "row_id")
    assert [{k: r[k] for k in numbers} for r in rows] == [{k: r[k] for k in numbers} for r in tables.summarize(one)]
    (tmp_path / "sharded" / "episodes.shard1of2.jsonl").unlink()
    merge_results(tmp_path / "sharded")
    assert "episodes.shard1of2.jsonl is missing" in capsys.readouterr().out


def test_other_settings_do_not_resume_old_records(tmp_path, monkeypatch, capsys):
    _fake_suites(monkeypatch, tasks_per_suite=1, trials=1)
    base = dict(model="tiny", trials=1, policies=["none", "strict_guarded"], rankers=["random"], max_steps=3,
                out=tmp_path, progress=False)
    run_rollouts(RolloutConfig(**base))
    run_rollouts(RolloutConfig(**base, options={"k_stable": 100}))  # another --option: its own episodes
    run_rollouts(RolloutConfig(**base, options={"k_stable": 100}))  # the same again: resumed, nothing reruns
    recs = records.read_records(tmp_path)
    assert len(recs) == 3 and len(set((tmp_path / "episodes.jsonl").read_text().splitlines())) == 3
    rows = {json.dumps(r["setting"].get("options")): r for r in tables.summarize(recs)}
    assert sorted(rows) == ['null', '{"k_stable": "100"}', '{}'] and rows["null"]["policy"] == "none"
    van, plain, k100 = rows["null"], rows["{}"], rows['{"k_stable": "100"}']
    text = tables.markdown(list(rows.values()))
    assert f"| random [{k100['row_id']}] |" in text and "k_stable" in text.split("Settings of the tagged rows")[1]
    assert plain["row_id"] != k100["row_id"] and plain["base_id"] == k100["base_id"] == van["base_id"]
    assert k100["delta_latency_ms"] is not None  # still compared with the same vanilla row
    run_rollouts(RolloutConfig(**{**base, "max_steps": 2}))  # another step limit: vanilla reruns too
    assert len(records.read_records(tmp_path)) == 5
    capsys.readouterr()
    merge_results(tmp_path)
    assert "has 0 episode(s)" not in capsys.readouterr().out


def test_one_checkpoint_for_several_suites_uses_each_suites_statistics(tmp_path, monkeypatch):
    calls = []

    def loader(name, *, device, dtype, suite):
        calls.append((name, suite))
        policy = load_policy("tiny")

        def bind(key):
            return replace(policy, unnorm_key=key, rebind=bind)

        return bind(suite)

    _fake_suites(monkeypatch, tasks_per_suite=1, trials=1)
    cfg = RolloutConfig(model="multi", suites=["libero_spatial", "libero_goal"], trials=1, policies=["none"],
                        max_steps=2, out=tmp_path, progress=False)
    run_rollouts(cfg, loader)
    recs = sorted(records.read_records(tmp_path), key=lambda r: r["suite"])
    assert calls == [("multi", "libero_spatial")]  # loaded once
    assert [(r["suite"], r["unnorm_key"]) for r in recs] == [("libero_goal", "libero_goal"),
                                                             ("libero_spatial", "libero_spatial")]


def test_a_new_checkpoint_loads_after_the_previous_one_is_freed(tmp_path, monkeypatch):
    import weakref

    previous: list[weakref.ref] = []

    def loader(name, *, device, dtype, suite):
        assert all(ref() is None for ref in previous), "the previous checkpoint is still in memory"
        policy = load_policy("tiny")
        previous.append(weakref.ref(policy.model))
        return policy

    _fake_suites(monkeypatch, tasks_per_suite=1, trials=1)
    cfg = RolloutConfig(model="ckpt-{suite}", suites=["libero_spatial", "libero_object", "libero_goal"], trials=1,
                        policies=["none", "strict_guarded"], rankers=["vla_cache"], max_steps=2, out=tmp_path,
                        progress=False)
    run_rollouts(cfg, loader)
    assert len(previous) == 3 and len(records.read_records(tmp_path)) == 6


def test_recorder_gets_control_steps_and_vanilla_episodes_are_saved(tmp_path, monkeypatch):
    made = _fake_suites(monkeypatch, tasks_per_suite=1, trials=1)
    est = tmp_path / "est.safetensors"
    torch.manual_seed(0)
    jnd_patch.save_estimator(jnd_patch.JNDEstimator(jnd_patch.EstimatorConfig(dim=64, reduction=8, views=2,
                                                                              backbone="openvla_oft")), est)
    frames = tmp_path / "frames"
    cfg = RolloutConfig(model="tiny-oft", trials=1, policies=["none", "strict_guarded"], rankers=["jnd"],
                        estimator=str(est), max_steps=24, out=tmp_path / "run", save_frames=frames, save_every=16,
                        progress=False)
    with pytest.raises(JNDPatchError, match="--save-frames needs a recorder"):
        run_rollouts(cfg)  # the rollouts draw nothing themselves (they never import jnd_patch.viz)
    run_rollouts(cfg, recorder=viz.EpisodeRecorder(frames, every=cfg.save_every))
    recs = {r["policy"]: r for r in records.read_records(tmp_path / "run")}
    for policy in ("none", "strict_guarded"):
        gif, sheet = Path(recs[policy]["frames"]), Path(recs[policy]["sheet"])
        assert gif.is_file() and sheet == frames / f"{gif.stem}_sheet.png" and sheet.is_file()
        assert sorted(p.name for p in (frames / gif.stem).iterdir()) == ["step_0000.png", "step_0016.png"]
    assert len(made["libero_spatial"][0].sent[0]) == 2
    off = tmp_path / "off"
    run_rollouts(RolloutConfig(**{**cfg.__dict__, "out": off, "save_frames": None}))
    assert sorted(p.name for p in off.iterdir()) == ["episodes.jsonl", "results.json", "results.md"]
    assert all(r["frames"] is None and r["sheet"] is None for r in records.read_records(off))


# ---- one short real LIBERO episode, through the script --------------------------------------
def test_real_libero_episode_through_the_script(tmp_path, capsys):
    pytest.importorskip("libero.libero", reason="LIBERO simulator not installed (pip install 'jnd-patch[libero]')")
    out, frames = tmp_path / "run", tmp_path / "frames"
    argv = ["--model", "tiny", "--suite", "libero_spatial", "--task-ids", "0", "--trials", "1", "--max-steps", "3",
            "--policy", "strict_guarded", "--ratio", "0.6", "--ranker", "vla_cache", "--out", str(out),
            "--save-frames", str(frames), "--save-every", "2", "--no-progress"]
    script = _script()
    assert script.main(argv) == 0
    (rec,) = records.read_records(out)
    assert rec["error"] is None and rec["steps"] == 3 and rec["queries"] == 3 and rec["ranker"] == "vla_cache"
    assert rec["relative_flops"][0] == 1.0 and all(r < 1.0 for r in rec["relative_flops"][1:])
    assert all(a > 0 for a in rec["achieved"][1:]) and rec["random_weights"]
    gif = Path(rec["frames"])
    assert gif.is_file() and gif.name.startswith("libero_spatial_task0_trial0_strict_guarded_0.6_vla_cache_")
    assert Path(rec["sheet"]) == frames / f"{gif.stem}_sheet.png" and Path(rec["sheet"]).is_file()
    assert sorted(p.name for p in (frames / gif.stem).iterdir()) == ["step_0000.png", "step_0002.png"]
    md = (out / "results.md").read_text()
    assert tables.TINY_WARNING in md and "| vla_cache |" in md
    assert json.loads((out / "results.json").read_text())["rows"][0]["queries"] == 3
    assert "Tiny random stand-in" in capsys.readouterr().out
    lines = (out / "episodes.jsonl").read_text().count("\n")
    assert script.main(argv) == 0  # resume: everything is recorded, nothing reruns
    assert (out / "episodes.jsonl").read_text().count("\n") == lines
    assert script.main(["--merge", "--out", str(out)]) == 0


def test_patch_options_pass_through_the_cli(tmp_path):
    script = _script()
    args = script.parse_args(["--option", "k_stable=150", "--option", "compress_views=(0,)", "--option", "x=abc"])
    assert parse_options(args.options) == {"k_stable": 150, "compress_views": (0,), "x": "abc"}
    assert parse_options(["margin=inf", "m=-inf", "n=1e-3"]) == {"margin": float("inf"), "m": float("-inf"), "n": 1e-3}
    with pytest.raises(JNDPatchError, match="KEY=VALUE"):
        parse_options(["k_stable"])
    cfg = script.config(script.parse_args(["--ranker", "random", "--option", "bogus=1", "--out", str(tmp_path)]))
    assert cfg.options == {"bogus": 1}
    with pytest.raises(JNDPatchError, match=r"unknown option\(s\) \['bogus'\]"):
        Rollout(cfg).load("libero_spatial")


def test_real_libero_oft_episode_reads_wrist_camera_and_proprio(capsys):
    pytest.importorskip("libero.libero", reason="LIBERO simulator not installed (pip install 'jnd-patch[libero]')")
    from jnd_patch.libero import load_tasks

    (task,) = load_tasks("libero_spatial", [0])
    assert capsys.readouterr().out == ""  # stdout is for results (pages tee it); LIBERO's "[info]" line is not
    with pytest.raises(JNDPatchError, match=r"task\(s\) \[0\] more than once"):  # else run twice
        load_tasks("libero_spatial", [0, 1, 0])
    with pytest.raises(JNDPatchError, match=r"task id\(s\) \[10\] do not exist"):
        load_tasks("libero_spatial", [10])
    policy, seen, raw = load_policy("tiny-oft"), [], []
    env_step = None
    try:
        env = task.env()
        env_step = env.step

        def step(action):  # keep the raw observations the policy's inputs come from
            out = env_step(action)
            raw.append(out[0])
            return out

        env.step = step
        with jnd_patch.apply(policy.model, None, policy="strict_guarded", ratio=0.6, ranker="vla_cache") as handle:
            result = run_episode(policy, task, 0, handle=handle, max_steps=9, on_query=seen.append)
    finally:
        task.close()
    assert result.steps == 9 and [o.step for o in seen] == [0, 8] and len(result.queries) == 2  # 8-action chunks
    assert result.queries[1].relative_flops < 1.0
    before = [raw[protocol.WAIT_STEPS - 1], raw[protocol.WAIT_STEPS + 7]]  # the observations queried
    for ob, obs in zip(seen, before, strict=True):
        wrist = protocol.preprocess_image(obs[protocol.WRIST_CAMERA])
        assert len(ob.images) == 2 and np.array_equal(ob.images[1], wrist)
        assert not np.array_equal(ob.images[0], ob.images[1])
        assert np.allclose(ob.proprio, protocol.proprio_state(obs)) and np.isfinite(ob.proprio).all()
    assert not np.allclose(seen[0].proprio, seen[1].proprio)  # the arm moved


def test_wilson_interval_matches_hand_values():
    lo, hi = tables.wilson_interval(3, 10)
    assert abs(lo - 10.77893) < 1e-3 and abs(hi - 60.32268) < 1e-3  # textbook 3/10 at z = 1.96
    assert tables.wilson_interval(0, 20)[0] == 0.0 and tables.wilson_interval(20, 20)[1] == 100.0
    assert all(map(math.isnan, tables.wilson_interval(0, 0)))


def test_init_states_from_demos_are_other_episodes(tmp_path, monkeypatch):
    """``--init-states heldout-demos:DIR`` hands the tasks to ``with_init_states`` (the split itself is
    tested in test_policies.py) and keys its episodes apart from the benchmark's, so validation
    rollouts never merge into a benchmark row; a malformed value is refused before anything loads."""
    _fake_suites(monkeypatch, tasks_per_suite=1, trials=2)
    asked = []

    def fake_with_init_states(tasks, init_states, policy_dir, trials):
        asked.append((init_states, policy_dir, trials))
        return list(tasks)

    monkeypatch.setattr("jnd_patch.libero.run.with_init_states", fake_with_init_states)
    base = dict(model="tiny", trials=2, policies=["none"], max_steps=3, out=tmp_path, progress=False)
    run_rollouts(RolloutConfig(**base))
    run_rollouts(RolloutConfig(**base, init_states="heldout-demos:demos"))
    assert asked == [("benchmark", "tiny", 2), ("heldout-demos:demos", "tiny", 2)]
    recs = records.read_records(tmp_path)
    assert len(recs) == 4 and len({r["key"] for r in recs}) == 4
    assert sorted(r["fingerprint"].get("init_states", "benchmark") for r in recs) == [
        "benchmark", "benchmark", "heldout-demos:demos", "heldout-demos:demos"]
    assert len({r["base_id"] for r in recs}) == 2  # two vanilla rows, one per set of initial states
    with pytest.raises(JNDPatchError, match="--init-states 'heldout': use one of"):
        run_rollouts(RolloutConfig(**{**base, "init_states": "heldout"}))

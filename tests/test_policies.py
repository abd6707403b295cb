"""Behaviour-cloning policies: demonstration files, the cache, training, checkpoints, the plugin on them."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import jnd_patch
from jnd_patch.families.loading import load_policy
from jnd_patch.families.normalise import Normaliser
from jnd_patch.families.policies import BCOFT, POLICY_TAG, BCOpenVLA, action_tokens
from jnd_patch.libero import demos
from jnd_patch.testing import random_pixel_values
from jnd_patch.training import policy_data as bc_data
from jnd_patch.training.policy_train import SELECTION, BCConfig, best_checkpoint, train
from jnd_patch.training.report import run_markdown

h5py = pytest.importorskip("h5py")
TASK = SimpleNamespace(name="pick_up_the_soup_and_place_it_in_the_basket", suite="libero_object", task_id=0,
                       instruction="pick up the soup and place it in the basket", bddl_file="soup.bddl")
SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints"


def _fake_result(index: int, steps: int = 12, res: int = 32, seed: int = 0) -> dict:
    """A demonstration whose action follows a bright square's position (so vision matters)."""
    rng = np.random.default_rng(seed + index)
    frames = np.zeros((steps, res, res, 3), np.uint8)
    actions = np.zeros((steps, 7))
    for t in range(steps):
        x = int(rng.integers(0, res - 8))
        frames[t, 4:12, x : x + 8] = 255
        actions[t, 0] = 2 * x / (res - 8) - 1
        actions[t, 6] = 1.0 if t > steps // 2 else -1.0
    d = {"actions": actions, "states": rng.normal(size=(steps, 5)), "rewards": np.zeros(steps),
         "dones": np.r_[np.zeros(steps - 1), 1], "agentview_rgb": frames, "eye_in_hand_rgb": frames[:, ::-1].copy(),
         "ee_pos": rng.normal(size=(steps, 3)), "ee_ori": rng.normal(size=(steps, 3)),
         "gripper_states": rng.normal(size=(steps, 2)), "joint_states": rng.normal(size=(steps, 7)),
         "init_state": rng.normal(size=5)}
    d["ee_states"] = np.concatenate([d["ee_pos"], d["ee_ori"]], 1)
    spec = demos.DemoSpec("libero_object", 0, index, "soup.bddl", 0.1, res, True, 280)
    return {"spec": spec, "data": d, "meta": {"seed": index, "attempt": 0, "regrasps": 0, "noise": 0.1}}


@pytest.fixture
def demo_dir(tmp_path: Path) -> Path:
    for i in range(4):
        demos.write_demo(demos.demo_file(tmp_path, TASK.name), TASK, _fake_result(i))
    return tmp_path


def test_demo_file_has_libero_layout_and_round_trips(demo_dir: Path, tmp_path: Path) -> None:
    from jnd_patch.training.data import convert_libero_hdf5, read_shard

    path = demos.demo_file(demo_dir, TASK.name)
    with h5py.File(path) as f:
        assert json.loads(f["data"].attrs["problem_info"])["language_instruction"] == TASK.instruction
        g = f["data/demo_2"]
        assert g["actions"].shape == (12, 7) and g["obs/agentview_rgb"].shape == (12, 32, 32, 3)
        for k in ("ee_states", "gripper_states", "joint_states", "eye_in_hand_rgb"):
            assert k in g["obs"]
        assert g.attrs["init_state"].shape == (5,) and g.attrs["num_samples"] == 12
    assert demos.existing_demos(path) == {0, 1, 2, 3}
    shards = convert_libero_hdf5([path], tmp_path / "shards", views=2)
    rows = read_shard(shards[0])
    assert len(rows) == 48 and rows[0].frames.shape == (2, 224, 224, 3)
    assert rows[0].instruction == TASK.instruction
    expected = np.concatenate([_fake_result(0)["data"]["ee_states"][0], _fake_result(0)["data"]["gripper_states"][0]])
    np.testing.assert_allclose(rows[0].proprio, expected, rtol=1e-6)


def test_torn_demo_is_dropped_on_resume(demo_dir: Path) -> None:
    path = demos.demo_file(demo_dir, TASK.name)
    with h5py.File(path, "a") as f:
        f["data/demo_3"].attrs["complete"] = False  # as if the process died while writing it
    assert demos.existing_demos(path) == {0, 1, 2}
    with h5py.File(path) as f:
        assert "demo_3" not in f["data"]


def test_cache_maps_gripper_and_chunks_within_episodes(demo_dir: Path, tmp_path: Path) -> None:
    cache = bc_data.build_cache(demo_dir, tmp_path / "cache", views=2, progress=False)
    assert cache.frames.shape == (48, 2, 224, 224, 3) and cache.num_episodes == 4
    raw = _fake_result(0)["data"]["actions"]
    np.testing.assert_array_equal(cache.actions[:12, -1], (1 - np.sign(raw[:, -1])) / 2)  # 1 open, 0 close
    chunk = cache.chunk(np.array([10, 11, 12]), 4)
    np.testing.assert_array_equal(chunk[0], cache.actions[[10, 11, 11, 11]])  # the episode's last action repeats
    np.testing.assert_array_equal(chunk[2], cache.actions[12:16])
    again = bc_data.build_cache(demo_dir, tmp_path / "cache", views=2, progress=False)
    assert again.frames.filename == cache.frames.filename  # unchanged demos: reused


def test_a_second_cache_build_waits_for_the_first_and_reuses_it(demo_dir: Path, tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """Two fine-tunes started side by side share DEMOS/.bc-cache: the second must wait for the first's
    build (not truncate its memory-mapped frames under it) and then reuse it. Planted bug, reproducible:
    replace the ``with _exclusive(...)`` block in ``policy_data.build_cache`` by its ``_write_cache``
    call -> the waiting build writes the cache again (``writes`` below is not empty)."""
    import fcntl
    import shutil
    import threading

    built = bc_data.build_cache(demo_dir, tmp_path / "elsewhere", progress=False)  # the other process's build
    writes: list[Path] = []
    real_write = bc_data._write_cache
    monkeypatch.setattr(bc_data, "_write_cache", lambda root, *a: (writes.append(root), real_write(root, *a)))
    root = tmp_path / "cache"
    root.mkdir()
    got: dict = {}
    thread = threading.Thread(target=lambda: got.update(cache=bc_data.build_cache(demo_dir, root, progress=False)))
    with open(root / ".lock", "a") as other:
        fcntl.flock(other, fcntl.LOCK_EX)  # the other process is building
        thread.start()
        thread.join(0.5)
        assert writes == [], "the second build did not wait for the first"
        assert thread.is_alive() and not (root / "meta.json").exists()
        for name in ("frames.npy", "actions.npy", "proprio.npy", "episode.npy", "step.npy", "meta.json"):
            shutil.copy(built.root / name, root / name)  # ... and finishes (meta.json last)
        fcntl.flock(other, fcntl.LOCK_UN)
    thread.join(30)
    assert not thread.is_alive() and writes == []  # reused, not written again
    np.testing.assert_array_equal(got["cache"].frames, built.frames)
    np.testing.assert_array_equal(got["cache"].actions, built.actions)


def test_normaliser_and_action_tokens_follow_openvla() -> None:
    norm = Normaliser({"q01": [-0.5] * 6 + [0.0], "q99": [0.5] * 6 + [1.0], "mask": [True] * 6 + [False]})
    a = np.array([0.25, -0.5, 0.5, 0.0, 1.0, -1.0, 1.0])
    n = norm.normalise(a)
    np.testing.assert_allclose(n, [0.5, -1.0, 1.0, 0.0, 1.0, -1.0, 1.0])  # clipped, gripper untouched
    np.testing.assert_allclose(norm.unnormalise(n), [0.25, -0.5, 0.5, 0.0, 0.5, -0.5, 1.0])
    tokens = action_tokens(np.array([-1.0, 0.0, 1.0]))
    assert tokens.tolist() == [31999, 32000 - 128, 31744]


@pytest.mark.parametrize("family", ["openvla", "oft"])
def test_training_lowers_loss_and_checkpoint_reloads_identically(demo_dir: Path, tmp_path: Path, family: str) -> None:
    cache = bc_data.build_cache(demo_dir, tmp_path / "cache", views=2, progress=False)
    cfg = BCConfig(family=family, steps=30, batch_size=4, lr=2e-3, warmup=2, heldout=0.25, eval_every=10,
                   eval_frames=12, save_every=15, hidden=32, layers=2, channels=8, vision_dim=16)
    out = tmp_path / "policy"
    final = train(cache, cfg, out, progress=False, command="test")
    model = (BCOFT if family == "oft" else BCOpenVLA).from_pretrained(out)
    key = "l1" if family == "oft" else "ce"
    assert final["train"][key] < 0.9 * _untrained_loss(cache, cfg, family)
    assert model.provenance["data"]["heldout_episodes"] and model.provenance["step"] == 30
    assert json.loads((out / "config.json").read_text())[POLICY_TAG] == family
    history = model.provenance["history"]  # OUT.best: the evaluation with the lowest held-out loss
    best = (BCOFT if family == "oft" else BCOpenVLA).from_pretrained(best_checkpoint(out))
    losses = [h["heldout"][SELECTION[family]] for h in history]
    assert [h["step"] for h in history] == [10, 20, 30]
    assert best.provenance["step"] == history[losses.index(min(losses))]["step"]
    page = run_markdown(out).splitlines()  # the training report reads the same history back
    rows = [line for line in page if line.startswith("| ") and line[2].isdigit()]
    assert [r.split(" | ")[0] for r in rows] == ["| 10", "| 20", "| 30"]
    assert [r.endswith("| yes |") for r in rows] == [h["step"] == best.provenance["step"] for h in history]
    policy = load_policy(str(out))
    images = [np.asarray(cache.frames[0, v]) for v in range(policy.views)]
    proprio = cache.proprio[0].astype(np.float64) if policy.uses_proprio else None
    first = policy.predict(images, TASK.instruction, proprio)
    second = load_policy(str(out)).predict(images, TASK.instruction, proprio)
    np.testing.assert_array_equal(first, second)
    assert first.shape == ((8, 7) if family == "oft" else (1, 7))


def _untrained_loss(cache, cfg: BCConfig, family: str) -> float:
    from jnd_patch.training.policy_train import Batches, action_stats, evaluate, proprio_stats

    cls = BCOFT if family == "oft" else BCOpenVLA
    extra = {"proprio_stats": proprio_stats(cache.proprio)} if family == "oft" else {}
    torch.manual_seed(cfg.seed)
    model = cls(hidden=cfg.hidden, layers=cfg.layers, channels=cfg.channels, vision_dim=cfg.vision_dim,
                action_stats=action_stats(cache.actions), **extra)
    rows = np.arange(len(cache.episode))[:12]
    return evaluate(model, Batches(cache, rows, family, model, 0), rows, 4)["l1" if family == "oft" else "ce"]


@pytest.mark.parametrize("cls", [BCOpenVLA, BCOFT])
def test_apply_recognises_bc_models_and_is_exact_at_ratio_zero(cls) -> None:
    torch.manual_seed(0)
    model = cls(hidden=32, layers=4, channels=8, vision_dim=16)
    oft = cls is BCOFT
    ids = torch.tensor([[1, 5, 6, 7, 8]])
    pv = random_pixel_values(0, views=2 if oft else 1)
    args = (ids, pv, torch.zeros(1, 8)) if oft else (ids, pv)
    before = model.predict_action(*args)
    with jnd_patch.apply(model, None, policy="strict_guarded", ratio=0.0, ranker="random") as handle:
        assert handle.layout.views == (2 if oft else 1) and handle.layout.bidirectional == oft
        patched = model.predict_action(*args)
    np.testing.assert_array_equal(before, patched)


@pytest.mark.skipif(not SHIPPED.is_dir(), reason="no shipped checkpoints in this checkout")
@pytest.mark.parametrize("name", sorted(p.name for p in SHIPPED.glob("*") if (p / "config.json").is_file())
                         if SHIPPED.is_dir() else [])
def test_shipped_checkpoint_loads_and_patches_exactly(name: str, capsys: pytest.CaptureFixture) -> None:
    policy = load_policy(str(SHIPPED / name))
    assert capsys.readouterr().out == ""  # stdout is for results (pages tee it); the hub mixin's chatter is not
    prov = policy.model.provenance
    assert prov["step"] > 0 and prov["final"]["heldout"] and prov["command"]
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (224, 224, 3), dtype=np.uint8) for _ in range(policy.views)]
    proprio = rng.normal(size=8) if policy.uses_proprio else None
    instruction = prov["data"]["instructions"][0]
    before = policy.predict(images, instruction, proprio)
    with jnd_patch.apply(policy.model, None, policy="strict_guarded", ratio=0.0, ranker="random"):
        np.testing.assert_array_equal(policy.predict(images, instruction, proprio), before)


# ---- the scripted expert in the real simulator ---------------------------------------------
def test_expert_records_a_successful_demo_and_resumes(tmp_path: Path) -> None:
    pytest.importorskip("libero")
    from jnd_patch.training.data import read_libero_hdf5

    s = demos.collect_demos("libero_object", [0], 1, tmp_path, res=64, noise=0.1, workers=1, progress=False)
    assert s["recorded"] == 1 and s["failed"] == 0, s
    (path,) = tmp_path.glob("*_demo.hdf5")
    with h5py.File(path) as f:
        g = f["data/demo_0"]
        n = int(g.attrs["num_samples"])
        assert g["obs/agentview_rgb"].shape == (n, 64, 64, 3) and g["dones"][-1] == 1  # ends on success
        assert np.all(np.abs(g["actions"][:, :6]) <= 1) and set(np.unique(g["actions"][:, 6])) <= {-1.0, 1.0}
    rows = list(read_libero_hdf5(path, views=2, every=40))
    assert rows[0].frames.shape == (2, 224, 224, 3) and rows[0].proprio.shape == (8,)
    again = demos.collect_demos("libero_object", [0], 1, tmp_path, res=64, workers=1, progress=False)
    assert again["requested"] == 0  # a rerun adds only what is missing


def test_multi_task_cache_keeps_each_demos_instruction_and_batches_one_prompt_length(tmp_path: Path) -> None:
    """Two tasks whose instructions differ in length: the cache keeps each demo's instruction, every
    batch holds one prompt length (the model takes unpadded prompts), and both lengths are drawn."""
    from jnd_patch.training.policy_train import Batches

    other = SimpleNamespace(name="pick_up_the_tomato_sauce_and_place_it_in_the_basket", suite="libero_object",
                            task_id=1, instruction="pick up the tomato sauce and place it in the basket",
                            bddl_file="sauce.bddl")
    (tmp_path / "demos").mkdir()
    for task in (TASK, other):
        for i in range(3):
            demos.write_demo(demos.demo_file(tmp_path / "demos", task.name), task, _fake_result(i, seed=task.task_id))
    cache = bc_data.build_cache(tmp_path / "demos", tmp_path / "cache", views=2, progress=False)
    assert sorted(set(cache.instructions)) == sorted({TASK.instruction, other.instruction})
    assert cache.instructions.count(other.instruction) == cache.instructions.count(TASK.instruction) == 3
    model = BCOFT(hidden=32, layers=1, channels=8, vision_dim=16)
    batches = Batches(cache, np.arange(len(cache.episode)), "oft", model, seed=0)
    lengths = set()
    for _ in range(20):
        rows, _ = batches.draw(4)
        (length,) = set(batches.prompt_length(rows))  # one length per batch
        lengths.add(int(length))
        assert batches.inputs(rows)["input_ids"].shape[0] == 4
    assert len(lengths) == 2
    with pytest.raises(jnd_patch.JNDPatchError, match="one prompt length"):
        batches.draw(len(cache.episode))  # more rows than one length holds
    cfg = BCConfig(family="oft", steps=4, batch_size=4, warmup=1, heldout=0.34, eval_every=4, eval_frames=12,
                   save_every=4, hidden=32, layers=1, channels=8, vision_dim=16)
    final = train(cache, cfg, tmp_path / "policy", progress=False, command="test")
    assert np.isfinite(final["heldout"]["l1"]) and len(final["train"]) == len(final["heldout"])
    with pytest.raises(jnd_patch.JNDPatchError, match="--eval-every must be an int >= 1, got 0"):
        train(cache, BCConfig(**{**cfg.__dict__, "eval_every": 0}), tmp_path / "zero", progress=False)


def test_gaussian_bin_targets_centre_on_the_token_and_tend_to_cross_entropy() -> None:
    """The histogram loss: a normalised Gaussian over the 256 bins peaked at the target token; as sigma
    shrinks the loss is the one-hot cross-entropy (an off-by-one bin offset breaks the equality)."""
    from jnd_patch.families.openvla import ACTION_TOKEN_START, N_BINS
    from jnd_patch.training.policy_train import gaussian_bin_targets, loss_and_metrics

    tokens = torch.tensor([[ACTION_TOKEN_START, ACTION_TOKEN_START + 100, ACTION_TOKEN_START + N_BINS - 1]])
    q = gaussian_bin_targets(tokens, 2.0)
    assert q.shape == (1, 3, N_BINS)
    torch.testing.assert_close(q.sum(-1), torch.ones(1, 3))
    assert q.argmax(-1).tolist() == [[0, 100, N_BINS - 1]]
    torch.testing.assert_close(q[0, 1, 98], q[0, 1, 102])  # symmetric around the token
    assert 0 < q[0, 1, 103] < q[0, 1, 101] < q[0, 1, 100]

    class Fixed(torch.nn.Module):  # teacher_forced_logits from fixed random logits
        def __init__(self) -> None:
            super().__init__()
            self.logits = torch.randn(2, 7, 32064, generator=torch.Generator().manual_seed(0))

        def teacher_forced_logits(self, *_):
            return self.logits

    target = ACTION_TOKEN_START + torch.randint(0, N_BINS, (2, 7), generator=torch.Generator().manual_seed(1))
    inputs = {"input_ids": None, "pixel_values": None}
    sharp, m = loss_and_metrics(Fixed(), "openvla", inputs, target, label_sigma=1e-3)
    torch.testing.assert_close(sharp, torch.tensor(m["ce"]))
    wide, m = loss_and_metrics(Fixed(), "openvla", inputs, target, label_sigma=3.0)
    assert m["loss"] == float(wide) and abs(float(wide) - m["ce"]) > 1e-3


def test_collect_starts_from_the_policys_own_training_or_heldout_demo_states(tmp_path: Path) -> None:
    """``--init-states train-demos|heldout-demos`` (collect, rollouts): each task's trials start from the recorded
    initial states of the demonstrations the policy trained on (or held out), never the benchmark's."""
    from jnd_patch.libero.env import LiberoTask
    from jnd_patch.libero.splits import by_file, demo_files, demo_state_tasks, episode_sources, policy_split

    root = tmp_path / "demos"
    root.mkdir()
    names = ("pick_up_the_soup", "pick_up_the_milk")
    for t, name in enumerate(names):
        task = SimpleNamespace(name=name, suite="libero_object", task_id=t, instruction=name.replace("_", " "),
                               bddl_file=f"{name}.bddl")
        for i in range(4):
            demos.write_demo(demos.demo_file(root, name), task, _fake_result(i, seed=100 * t))
    cache = bc_data.build_cache(root, tmp_path / "cache", views=2, progress=False)
    cfg = BCConfig(family="oft", steps=1, batch_size=2, warmup=1, heldout=0.5, eval_every=1, eval_frames=4,
                   save_every=1, hidden=32, layers=2, channels=8, vision_dim=16)
    train(cache, cfg, tmp_path / "policy", progress=False, command="test")
    held = set(json.loads((tmp_path / "policy" / "config.json").read_text())["provenance"]["data"]["heldout_episodes"])
    tasks = [LiberoTask("libero_object", t, name, name.replace("_", " "), "x.bddl", np.zeros((50, 5)))
             for t, name in enumerate(names)]
    sources = episode_sources(root)
    for heldout in (False, True):
        want = {name: [_fake_result(d, seed=100 * t)["data"]["init_state"] for e, (p, d) in enumerate(sources)
                       if p.name.startswith(name) and (e in held) == heldout] for t, name in enumerate(names)}
        fewest = min(len(v) for v in want.values())
        assert fewest >= 1  # the seeded split leaves both tasks demos on each side
        got = demo_state_tasks(tasks, tmp_path / "policy", root, heldout=heldout, trials=fewest)
        for task, name in zip(got, names, strict=True):
            np.testing.assert_array_equal(task.init_states, np.stack(want[name][:fewest]))
            assert task.num_trials == fewest and task.instruction == name.replace("_", " ")
        with pytest.raises(jnd_patch.JNDPatchError, match=f"pass --trials {fewest} or less"):
            demo_state_tasks(tasks, tmp_path / "policy", root, heldout=heldout, trials=fewest + 5)
    # the estimator's expert frames: the same training split, converted per file
    from jnd_patch.training.data import convert_libero_hdf5, read_shard

    split = policy_split(tmp_path / "policy", root)
    shards = convert_libero_hdf5(demo_files(root), tmp_path / "shards", views=2,
                                 demos=by_file(split["train"]))
    rows = [r for p in shards for r in read_shard(p)]
    train_rows = cache.episode_rows(np.array(sorted(set(range(cache.num_episodes)) - held)))
    assert len(rows) == len(train_rows) == 12 * len(split["train"])
    np.testing.assert_allclose(np.sort(np.stack([r.proprio for r in rows]), 0), np.sort(cache.proprio[train_rows], 0),
                               rtol=1e-6)
    # the estimator's data: that training split less one validation demo per task, held-out demos in neither;
    # the validation demo is the last, never the start of a train-demos rollout (the first version set the
    # first apart, the state trial 0 of every estimator rollout started from)
    from jnd_patch.training import demo_shards

    est = demo_shards.estimator_split(tmp_path / "policy", root, 1)
    train_by_file = by_file(split["train"])
    assert est["validation"] == {k: v[-1:] for k, v in train_by_file.items()}
    assert est["train"] == {k: v[:-1] for k, v in train_by_file.items()}
    trials = min(len(v) for v in est["train"].values())
    for t, (task, name) in enumerate(zip(demo_state_tasks(tasks, tmp_path / "policy", root, heldout=False,
                                                          trials=trials), names, strict=True)):
        (val,) = est["validation"][f"{name}_demo.hdf5"]
        val_state = _fake_result(val, seed=100 * t)["data"]["init_state"]
        assert not any(np.array_equal(start, val_state) for start in task.init_states)
    with pytest.raises(jnd_patch.JNDPatchError, match="smaller --validation-per-task"):
        demo_shards.estimator_split(tmp_path / "policy", root, 4)
    assert demo_shards.main(["--policy", str(tmp_path / "policy"), "--demos", str(root), "--out",
                             str(tmp_path / "est"), "--views", "1", "--every", "3"]) == 0
    val = [r for p in sorted((tmp_path / "est" / "validation").glob("*.safetensors")) for r in read_shard(p)]
    assert len(val) == 4 * len(est["validation"]) and val[0].frames.shape[0] == 1  # 12 frames, every 3rd
    assert json.loads((tmp_path / "est" / "split.json").read_text())["validation"] == est["validation"]
    wrong = [LiberoTask("libero_object", 0, names[0], "x", "x.bddl", np.zeros((50, 7)))]
    with pytest.raises(jnd_patch.JNDPatchError, match="demos of another task"):
        demo_state_tasks(wrong, tmp_path / "policy", root, heldout=False, trials=1)


def test_logits_to_keep_gives_the_last_rows_of_the_full_logits_and_a_usable_cache() -> None:
    """The OpenVLA stand-in's ``logits_to_keep=k`` (the greedy decode's prefill and the estimator's
    objective use it: the LM head is most of a small model's cost) returns exactly the last ``k`` rows of
    the full logits, and its cache decodes the next token as the full forward's does."""
    from jnd_patch.families.architectures import SmallOpenVLA
    from jnd_patch.hooks import compat
    from jnd_patch.testing import prompt_ids

    model = SmallOpenVLA(seed=0)
    ids, pixels = prompt_ids(12), random_pixel_values(0)
    with torch.no_grad():
        full = model(ids, attention_mask=torch.ones_like(ids), pixel_values=pixels)
        kept = model(ids, attention_mask=torch.ones_like(ids), pixel_values=pixels, logits_to_keep=7)
        assert kept.logits.shape[1] == 7
        torch.testing.assert_close(kept.logits, full.logits[:, -7:], rtol=0, atol=1e-6)
        nxt = full.logits[:, -1].argmax(-1, keepdim=True)
        steps = [model(nxt, pixel_values=pixels, past_key_values=compat.output_cache(out)).logits
                 for out in (full, kept)]
    torch.testing.assert_close(steps[0], steps[1], rtol=0, atol=0)


# ---- DAgger: extra (takeover) demonstrations and fine-tuning ------------------------------
def test_extra_demos_are_training_data_and_keep_the_main_split(demo_dir: Path, tmp_path: Path) -> None:
    """``--extra-demos``: the held-out split is drawn from the main demonstrations alone (the same
    as a run without extras), every extra episode is training data, and the stacked frames are
    each cache's own rows; ``--init`` starts from a checkpoint's weights and statistics."""
    from jnd_patch.libero.splits import policy_split
    from jnd_patch.training.policy_train import Batches, main

    extra_dir = tmp_path / "extra"
    extra_dir.mkdir()
    for i in range(2):
        demos.write_demo(demos.demo_file(extra_dir, TASK.name), TASK, _fake_result(i, steps=10, seed=50))
    main_cache = bc_data.build_cache(demo_dir, tmp_path / "c1", views=2, progress=False)
    extra_cache = bc_data.build_cache(extra_dir, tmp_path / "c2", views=2, progress=False)
    both = bc_data.with_extra(main_cache, extra_cache)
    assert both.frames.shape == (68, 2, 224, 224, 3) and both.num_episodes == 6
    rows = np.array([47, 48, 3, 67])
    np.testing.assert_array_equal(both.frames[rows], np.concatenate(
        [main_cache.frames[[47]], extra_cache.frames[[0]], main_cache.frames[[3]], extra_cache.frames[[19]]]))
    np.testing.assert_array_equal(both.chunk(np.array([47]), 3)[0], both.actions[[47, 47, 47]])  # no bleed across
    small = ["--family", "oft", "--batch-size", "2", "--warmup", "1", "--heldout", "0.25", "--eval-every", "1",
             "--eval-frames", "4", "--save-every", "1", "--hidden", "32", "--layers", "2", "--channels", "8",
             "--vision-dim", "16", "--no-progress"]
    base, tuned = tmp_path / "base", tmp_path / "tuned"
    assert main(["--demos", str(demo_dir), "--out", str(base), "--steps", "2", *small]) == 0
    assert main(["--demos", str(demo_dir), "--extra-demos", str(extra_dir), "--out", str(tuned), "--steps", "1",
                 "--lr", "0", "--init", str(base), "--no-progress"]) == 0  # size flags: the checkpoint's
    b, t = (json.loads((p / "config.json").read_text()) for p in (base, tuned))
    assert t["provenance"]["data"]["heldout_episodes"] == b["provenance"]["data"]["heldout_episodes"]
    assert {4, 5} <= set(t["provenance"]["data"]["train_episodes"])
    assert t["provenance"]["data"]["extra"]["demos"] == 2 and t["provenance"]["config"]["init"] == str(base)
    assert t["action_stats"] == b["action_stats"] and t["layers"] == 2  # the checkpoint's units and size
    for name, value in BCOFT.from_pretrained(base).state_dict().items():  # lr 0: still the initial weights
        torch.testing.assert_close(BCOFT.from_pretrained(tuned).state_dict()[name], value, rtol=0, atol=0)
    assert len(policy_split(tuned, demo_dir)["heldout"]) == 1  # the main demos still name its split
    train_rows = both.episode_rows(np.array(t["provenance"]["data"]["train_episodes"]))
    drawn = Batches(both, train_rows, "oft", BCOFT.from_pretrained(tuned), 0)
    assert {int(e) for _ in range(20) for e in both.episode[drawn.draw(2)[0]]} >= {4, 5}
    extra_rows = both.episode_rows(np.array([4, 5]))  # --extra-weight: 1 only the extras, 0 the plain draws
    only = Batches(both, train_rows, "oft", BCOFT.from_pretrained(tuned), 0, extra_rows=extra_rows, extra_weight=1.0)
    assert {int(e) for _ in range(20) for e in both.episode[only.draw(2)[0]]} == {4, 5}
    plain, zero = (Batches(both, train_rows, "oft", BCOFT.from_pretrained(tuned), 0, **kw)
                   for kw in ({}, {"extra_rows": extra_rows, "extra_weight": 0.0}))
    for _ in range(5):
        for got, want in zip(zero.draw(2), plain.draw(2), strict=True):
            np.testing.assert_array_equal(got, want)
    half = Batches(both, train_rows, "oft", BCOFT.from_pretrained(tuned), 0, extra_rows=extra_rows, extra_weight=0.5)
    assert sum(set(both.episode[half.draw(2)[0]]) <= {4, 5} for _ in range(200)) in range(80, 140)
    for bad, match in ((1.5, "a probability"), (-0.1, "a probability")):
        with pytest.raises(jnd_patch.JNDPatchError, match=match):
            Batches(both, train_rows, "oft", BCOFT.from_pretrained(tuned), 0, extra_rows=extra_rows, extra_weight=bad)
    with pytest.raises(jnd_patch.JNDPatchError, match="pass --extra-demos"):
        main(["--demos", str(demo_dir), "--out", str(tmp_path / "bad"), "--steps", "1", "--init", str(base),
              "--extra-weight", "0.5", "--no-progress"])
    with pytest.raises(jnd_patch.JNDPatchError, match="leave the size flags out"):
        main(["--demos", str(demo_dir), "--out", str(tmp_path / "bad"), "--steps", "1", "--init", str(base),
              "--layers", "3", "--no-progress"])
    with pytest.raises(jnd_patch.JNDPatchError, match="no config.json"):
        main(["--demos", str(demo_dir), "--out", str(tmp_path / "bad"), "--init", str(tmp_path / "none")])


def test_expert_takes_over_from_a_policys_state_and_finishes(tmp_path: Path) -> None:
    """DAgger's relabelling in the real simulator: the expert reads its phase from the state alone.
    Holding the object (the expert's own carry, handed to a fresh expert) resumes at ``lift``; a
    random policy's state after one chunk resumes at ``approach``; both finish the task, and the
    recorded takeover demonstration starts at the state the policy reached."""
    pytest.importorskip("libero.libero", reason="LIBERO simulator not installed (pip install 'jnd-patch[libero]')")
    from dataclasses import replace

    from jnd_patch.libero import load_tasks, protocol
    from jnd_patch.libero.expert import PickPlaceExpert, holding, measure
    from jnd_patch.training.takeover import collect_takeovers, takeover_step

    (task,) = load_tasks("libero_object", [0])
    task = replace(task, resolution=64)
    try:
        env = task.env()
        obs = task.reset(0)
        for _ in range(protocol.WAIT_STEPS):
            obs, _, _, _ = env.step(list(protocol.DUMMY_ACTION))
        first = PickPlaceExpert.for_env(env)
        rest = measure(env.sim, first.target).z_min
        for _ in range(task.max_steps):
            obs, _, _, _ = env.step(first.act(env).tolist())
            if first.phase == "carry":
                break
        assert first.phase == "carry" and holding(env, first.target)
        fresh = PickPlaceExpert.for_env(env)
        fresh.take_over(env, rest)
        assert fresh.phase == "lift"
        rows, done = demos.run_expert(env, obs, fresh, np.random.default_rng(0), noise=0.0, max_steps=200,
                                      frames=False)
        assert done and rows["dones"][-1] == 1
        policy = load_policy("tiny-oft")
        s = collect_takeovers(policy, [task], 1, 1, tmp_path, max_takeover=8)
        assert takeover_step(0, 0, 0, 8, 8) == 8 and s["recorded"] == 1 and s["phases"] == {"approach": 1}, s
        again = collect_takeovers(policy, [task], 1, 1, tmp_path, max_takeover=8)
        assert again["skipped"] == 1 and again["episodes"] == 0  # a rerun adds only what is missing
    finally:
        task.close()
    (path,) = tmp_path.glob("*_demo.hdf5")
    with h5py.File(path) as f:
        g = f["data/demo_0"]
        assert g.attrs["takeover_step"] == 8 and g["dones"][-1] == 1
        np.testing.assert_array_equal(g["states"][0], g.attrs["init_state"])  # it starts where the policy left
        assert g["obs/agentview_rgb"].shape[1:] == (64, 64, 3)

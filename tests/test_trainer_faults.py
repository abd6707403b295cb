"""Both trainers under faults: SIGKILL at points of a run (mid-save too), ``--resume``, the same final weights.

Real subprocesses of the trainer CLIs on tiny data, killed with ``kill -9``. The pause hook
(``jnd_patch.training.runtime.PAUSE_ENV``) only holds a save still at a chosen point so that
the kill lands there; nothing is mocked. On CPU the resumed run ends bit-identical to the
uninterrupted one (weights, optimizer state and every process's RNG state: ``torch.equal``),
because a checkpoint is replaced all-or-nothing and carries the optimizer, the RNG and the data
position. A resume with other data, layout, model or run settings is refused, naming it.
"""

import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from test_training import shards, synthetic_frames  # noqa: F401 - shards: a fixture, 2 shards of 4

from jnd_patch import JNDPatchError, load_estimator
from jnd_patch.families.architectures import small_llama_config
from jnd_patch.training import train as train_module
from jnd_patch.training.data import ShardWriter
from jnd_patch.training.runtime import PAUSE_ENV, STATE_KEY
from jnd_patch.training.train import main, optimizer_path

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
TIMEOUT = 300


def _start(args: list[str], log: Path, pause: str | None = None) -> subprocess.Popen:
    env = {**ENV, PAUSE_ENV: pause} if pause else ENV
    with open(log, "w") as f:
        return subprocess.Popen([sys.executable, "-m", *args], cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT)


def _run(args: list[str], log: Path) -> None:
    proc = _start(args, log)
    assert proc.wait(TIMEOUT) == 0, log.read_text()[-3000:]


def _kill_when(proc: subprocess.Popen, ready, log: Path) -> None:
    """SIGKILL ``proc`` as soon as ``ready()``; it must still be running then."""
    end = time.monotonic() + TIMEOUT
    while not ready():
        if proc.poll() is not None or time.monotonic() > end:
            proc.kill()
            raise AssertionError(f"the run ended (rc {proc.returncode}) before the kill point:\n"
                                 + log.read_text()[-3000:])
        time.sleep(0.01)
    os.kill(proc.pid, signal.SIGKILL)
    assert proc.wait(TIMEOUT) == -signal.SIGKILL


def _paused(log: Path, point: str):
    return lambda: f"paused at {point}" in log.read_text()


def _tensors(path: Path) -> dict[str, torch.Tensor]:
    with safe_open(str(path), framework="pt") as f:
        return {k: f.get_tensor(k) for k in f.keys()}


def assert_bit_identical(got: Path, want: Path) -> None:
    a, b = _tensors(got), _tensors(want)
    assert a.keys() == b.keys(), sorted(a.keys() ^ b.keys())
    differ = [k for k in a if not torch.equal(a[k], b[k])]
    assert not differ, f"{got.name}: {len(differ)} of {len(a)} tensors differ from the uninterrupted run: {differ[:4]}"


def assert_no_leftovers(folder: Path) -> None:
    left = [p.name for p in folder.rglob("*") if p.name.endswith((".tmp", ".commit"))]
    assert not left, f"staged files or journals left behind: {left}"


# ---- estimator trainer ------------------------------------------------------------------------
def _estimator_cli(data: Path, out: Path, *, full: bool = True) -> list[str]:
    """6 steps of 2 observations from 8: the stream crosses an epoch; noise perturbation: the RNG matters."""
    args = ["jnd_patch.training.train", "--model", "tiny", "--data", str(data), "--out", str(out), "--cpu",
            "--no-progress"]
    if full:
        args += ["--steps", "6", "--batch-size", "2", "--save-every", "2", "--lr", "3e-3", "--seed", "5",
                 "--perturbation", "noise", "--reduction", "8"]
    return args


@pytest.fixture(scope="module")
def estimator_reference(shards, tmp_path_factory):  # noqa: F811
    out = tmp_path_factory.mktemp("reference") / "est.safetensors"
    _run(_estimator_cli(shards, out), out.with_name("log"))
    assert load_estimator(out).config.training["step"] == 6
    return out


def _estimator_step(path: Path) -> int:
    return int(load_estimator(path).config.training["step"])


def _state_step(path: Path) -> int:
    with safe_open(str(path), framework="pt") as f:
        return int(json.loads(f.metadata()[STATE_KEY])["step"])


def test_a_resumed_optimizer_keeps_the_hyperparameters_it_was_built_with(tmp_path):
    """A resume with another --lr / --weight-decay trains with them (the docs: a flag given overrides);
    the moments come from the file. torch's load_state_dict alone takes the saved groups: the first
    version resumed a 3e-4 run at 3e-4 when asked for 1e-4, and recorded 1e-4 in the provenance."""
    import torch

    from jnd_patch.training.runtime import TrainingState, load_training_state, save_training_state

    w = torch.nn.Parameter(torch.ones(3))
    opt = torch.optim.AdamW([w], lr=3e-4, weight_decay=0.01)
    w.sum().backward()
    opt.step()
    save_training_state(tmp_path / "optim.safetensors", opt, TrainingState(step=1, rng=None, extra={}))
    again = torch.optim.AdamW([w], lr=1e-4, weight_decay=0.1)
    load_training_state(tmp_path / "optim.safetensors", again)
    assert (again.param_groups[0]["lr"], again.param_groups[0]["weight_decay"]) == (1e-4, 0.1)
    assert torch.equal(again.state[w]["exp_avg"], opt.state[w]["exp_avg"])


@pytest.mark.parametrize("scenario", ["after-first-checkpoint", "mid-save-staged", "mid-save-replacing",
                                      "first-save-staged"])
def test_estimator_killed_then_resumed_ends_bit_identical(shards, estimator_reference, tmp_path, scenario):  # noqa: F811
    out, log = tmp_path / "est.safetensors", tmp_path / "log"
    pause = {"mid-save-staged": "staged:2", "mid-save-replacing": "replacing:2", "first-save-staged": "staged:1"}
    proc = _start(_estimator_cli(shards, out), log, pause.get(scenario))
    if scenario == "after-first-checkpoint":
        _kill_when(proc, out.exists, log)
        resume = [*_estimator_cli(shards, out, full=False), "--resume"]  # flags left out: the checkpoint's
    else:
        _kill_when(proc, _paused(log, pause[scenario].split(":")[0]), log)
        resume = [*_estimator_cli(shards, out), "--resume"]
    if scenario == "mid-save-staged":  # the step-4 save was written but not committed: step 2 stands
        assert _estimator_step(out) == 2 and out.with_name(out.name + ".tmp").exists()
    elif scenario == "mid-save-replacing":  # torn on disk: estimator at 4, optimizer at 2, the journal says why
        assert _estimator_step(out) == 4 and _state_step(optimizer_path(out)) == 2
        assert out.with_name(out.name + ".commit").exists()
    elif scenario == "first-save-staged":  # nothing committed yet: a bare --resume starts over
        assert not out.exists()
    _run(resume, log)
    assert_bit_identical(out, estimator_reference)
    assert_bit_identical(optimizer_path(out), optimizer_path(estimator_reference))  # incl. the RNG states
    assert_no_leftovers(tmp_path)


LOAD_TARGET = train_module.load_target


def _small_target(monkeypatch, layers: int = 2) -> None:
    monkeypatch.setattr(train_module, "load_target", lambda name, seed, device: LOAD_TARGET(
        name, seed, device, config=small_llama_config(layers=layers)))


ESTIMATOR_REFUSALS = {
    "data": r"data: trained on 2 shard\(s\), 8 observations \(sha \w+\), this run has 3 shard\(s\), 9 observations",
    "layout": r"layout: trained on openvla, 1 view\(s\), 16x16 grid, dim 64, this run has openvla_oft, 2 view\(s\)",
    "architecture": r"architecture: trained on reduction 8, .*this run has reduction 4",
    "weights": r"model: trained on weights sha \w+, this run has weights sha \w+",
    "run": r"run: trained on seed 0, 1 observation\(s\) per process x 1 process\(es\), this run has seed 0, 2 ",
}


@pytest.mark.parametrize("change", ESTIMATOR_REFUSALS)
def test_estimator_resume_refuses_other_data_layout_model_or_run(shards, tmp_path, monkeypatch, change):  # noqa: F811
    _small_target(monkeypatch)
    out = tmp_path / "est.safetensors"
    common = ["--model", "tiny", "--data", str(shards), "--out", str(out), "--cpu", "--no-progress", "--batch-size",
              "1", "--reduction", "8"]
    assert main([*common, "--steps", "1"]) == 0
    if change == "data":
        with ShardWriter(tmp_path / "extra", description={"source": "synthetic"}) as w:
            w.add(synthetic_frames(1, seed=7)[0], "put the red block in the basket", episode=9, step=0)
        common[3:4] = [str(shards), str(tmp_path / "extra")]
    elif change == "layout":
        common[1] = "tiny-oft"
    elif change == "weights":
        _small_target(monkeypatch, layers=3)  # the same name, width and layout; other weights
    elif change == "run":
        common[-3] = "2"
    else:
        common[-1] = "4"
    refused = ESTIMATOR_REFUSALS[change]
    with pytest.raises(JNDPatchError, match=rf"--resume: the checkpoint in {re.escape(str(out))} does not match "
                                            rf"this run: .*{refused}"):
        main([*common, "--steps", "2", "--resume"])
    assert _estimator_step(out) == 1  # left as it was


# ---- behaviour-cloning trainer ----------------------------------------------------------------
@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory) -> Path:
    pytest.importorskip("h5py")
    from test_policies import TASK, _fake_result

    from jnd_patch.libero import demos

    root = tmp_path_factory.mktemp("demos")
    for i in range(4):
        demos.write_demo(demos.demo_file(root, TASK.name), TASK, _fake_result(i))
    return root


def _bc_cli(demos: Path, out: Path, *, full: bool = True) -> list[str]:
    args = ["jnd_patch.training.policy_train", "--demos", str(demos), "--out", str(out), "--no-progress"]
    if full:
        args += ["--steps", "6", "--batch-size", "4", "--warmup", "2", "--heldout", "0.25", "--eval-every", "6",
                 "--eval-frames", "8", "--save-every", "2", "--hidden", "32", "--layers", "2", "--channels", "8",
                 "--vision-dim", "16", "--seed", "3"]
    return args


@pytest.fixture(scope="module")
def bc_reference(demo_dir, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("bc-reference") / "policy"
    _run(_bc_cli(demo_dir, out), out.with_name("log"))  # also builds DEMOS/.bc-cache, which the others reuse
    return out


def _bc_step(last: Path) -> int:
    return int(json.loads((last / "config.json").read_text())["provenance"]["step"])


@pytest.mark.parametrize("scenario", ["after-first-checkpoint", "mid-save-staged", "mid-save-replacing",
                                      "best-save-staged", "final-save-replacing"])
def test_bc_killed_then_resumed_ends_bit_identical(demo_dir, bc_reference, tmp_path, scenario):
    out, log = tmp_path / "policy", tmp_path / "log"
    last = out.with_name("policy.last")
    # commits: OUT.last at steps 2, 4 (1-2), OUT.best (the one evaluation) and OUT.last at step 6 (3-4), final OUT (5)
    pause = {"mid-save-staged": "staged:2", "mid-save-replacing": "replacing:2", "best-save-staged": "staged:3",
             "final-save-replacing": "replacing:5"}
    proc = _start(_bc_cli(demo_dir, out), log, pause.get(scenario))
    if scenario == "after-first-checkpoint":
        _kill_when(proc, (last / "optimizer.safetensors").exists, log)
        resume = [*_bc_cli(demo_dir, out, full=False), "--resume"]  # flags left out: the checkpoint's
    else:
        _kill_when(proc, _paused(log, pause[scenario].split(":")[0]), log)
        resume = [*_bc_cli(demo_dir, out), "--resume"]
    if scenario == "mid-save-staged":
        assert _bc_step(last) == 2 and (tmp_path / "policy.last.tmp").is_dir()
    elif scenario == "mid-save-replacing":  # torn: 1 of the 4 files replaced, 3 still staged, the journal says why
        assert len(list((tmp_path / "policy.last.tmp").iterdir())) == 3 and (tmp_path / "policy.last.commit").exists()
    elif scenario == "best-save-staged":
        assert _bc_step(last) == 4 and (tmp_path / "policy.best.tmp").is_dir()
    elif scenario == "final-save-replacing":
        assert len(list((tmp_path / "policy.tmp").iterdir())) == 2 and (tmp_path / "policy.commit").exists()
    _run(resume, log)
    assert_bit_identical(out / "model.safetensors", bc_reference / "model.safetensors")
    for name in ("model.safetensors", "optimizer.safetensors"):  # the optimizer's file holds the RNG states too
        assert_bit_identical(last / name, bc_reference.with_name("policy.last") / name)
    assert_bit_identical(out.with_name("policy.best") / "model.safetensors",
                         bc_reference.with_name("policy.best") / "model.safetensors")
    assert_no_leftovers(tmp_path)


@pytest.fixture(scope="module")
def bc_checkpoint(demo_dir, tmp_path_factory):
    from jnd_patch.training.policy_data import build_cache
    from jnd_patch.training.policy_train import BCConfig, train

    cfg = BCConfig(steps=2, batch_size=2, warmup=1, heldout=0.25, eval_every=2, eval_frames=4, save_every=2,
                   hidden=32, layers=2, channels=8, vision_dim=16)
    out = tmp_path_factory.mktemp("bc-checkpoint") / "policy"
    cache = build_cache(demo_dir, demo_dir / ".bc-cache", progress=False)
    train(cache, cfg, out, progress=False)
    return cache, cfg, out


BC_REFUSALS = {
    "data": r"data: trained on 4 demos, 48 frames \(sha \w+\), this run has 5 demos, 60 frames",
    "family": r"family: trained on oft, this run has openvla",
    "model": r"model: trained on hidden 32, layers 2, .*this run has hidden 16, layers 2",
    "run": r"run: trained on seed 0, 2 rows per process x 1 process\(es\), heldout 0.25, this run has seed 1",
}


@pytest.mark.parametrize("change", BC_REFUSALS)
def test_bc_resume_refuses_other_data_family_model_or_run(bc_checkpoint, tmp_path, change):
    from test_policies import TASK, _fake_result

    from jnd_patch.libero import demos
    from jnd_patch.training.policy_data import build_cache
    from jnd_patch.training.policy_train import train

    cache, cfg, out = bc_checkpoint
    if change == "data":
        for i in range(5):
            demos.write_demo(demos.demo_file(tmp_path, TASK.name), TASK, _fake_result(i))
        cache = build_cache(tmp_path, tmp_path / "cache", progress=False)
    else:
        cfg = dataclasses.replace(cfg, **{"family": {"family": "openvla"}, "model": {"hidden": 16},
                                          "run": {"seed": 1}}[change])
    last = out.with_name("policy.last")  # the resume checkpoint
    refused = rf"--resume: the checkpoint in {re.escape(str(last))} does not match this run: .*{BC_REFUSALS[change]}"
    with pytest.raises(JNDPatchError, match=refused):
        train(cache, cfg, out, resume=True, progress=False)
    assert _bc_step(last) == 2

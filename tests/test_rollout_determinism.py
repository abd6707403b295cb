"""Rollouts as a promise: the same command gives the same episodes, sharded over two processes too.

On CPU, with one torch thread, an episode is a pure function of (checkpoint, setting, seed,
suite, task, trial): the record's ``actions_sha256`` (every executed action's float64 bytes),
success, steps and per-query FLOPs / achieved ratios are equal run for run. On a GPU, kernels
may reduce in another order (cuBLAS / SDPA algorithm choice, bf16), so actions can differ in
their last bits and an episode near a decision boundary can end differently; compare GPU
runs by their success rates, not episode by episode across machines. The same holds, more
rarely, across CPU models: the shipped OFT policy's 100 vanilla episodes of the closed-loop grid
had 34 successes on a 2.0 GHz Xeon against 31 on an AMD EPYC (tasks 3 and 5 differ; other
floating-point kernels), so each record names the CPU it ran on (``cpu``).
"""

import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file
from shipped import SHIPPED

from jnd_patch import pages
from jnd_patch.families.loading import policy_dtype
from jnd_patch.libero import records
from jnd_patch.libero.config import RolloutConfig, Setting
from jnd_patch.libero.run import Rollout, run_rollouts

ROOT = Path(__file__).resolve().parents[1]
OFT = str(SHIPPED["oft"])
SAME = ("key", "success", "steps", "actions_sha256", "queries", "relative_flops", "achieved", "episode_seed")
ARGS = dict(model=OFT, suites=["libero_object"], task_ids=[0], trials=2, max_steps=24, progress=False,
            policies=["none", "budgeted"], ratios=[0.875], rankers=["random"])


def _records(out: Path) -> dict[str, dict]:
    return {r["key"]: {k: r[k] for k in SAME} for r in records.read_records(out)}


def test_the_record_names_the_dtype_that_runs(tmp_path):
    cuda, cpu = torch.device("cuda"), torch.device("cpu")
    assert policy_dtype(OFT, cuda) == torch.float32  # a BC checkpoint runs float32 on CUDA too
    assert policy_dtype("tiny-oft", cuda) == torch.float32
    assert policy_dtype("openvla/openvla-7b-finetuned-libero-object", cuda) == torch.bfloat16
    assert policy_dtype("openvla/openvla-7b-finetuned-libero-object", cpu) == torch.float32
    assert policy_dtype(OFT, cuda, "bfloat16") == torch.bfloat16
    rollout = Rollout(RolloutConfig(model=OFT, policies=["none"], out=tmp_path))
    rollout.device = cuda  # what the record key would say on a GPU (no GPU needed to ask)
    assert rollout._fingerprint("libero_object", Setting("none", 0.0, "-"))[0]["dtype"] == "float32"


def test_a_policy_retrained_in_place_gets_new_records(tmp_path):
    """The same checkpoint path with other weights is other episodes: the weights' digest is in the
    fingerprint every row shares (``base``), so vanilla and the compressed rows move together and a
    rerun does not resume the old policy's records (drop ``weights_sha256`` from
    ``Rollout._fingerprint`` and the keys below coincide)."""
    ckpt = tmp_path / "policy"
    shutil.copytree(OFT, ckpt)
    config = RolloutConfig(model=str(ckpt), policies=["none", "budgeted"], rankers=["random"], out=tmp_path / "out")
    vanilla, pruned = Setting("none", 0.0, "-"), Setting("budgeted", 0.875, "random")
    before = [Rollout(config)._fingerprint("libero_object", s) for s in (vanilla, pruned)]
    assert all(fp[2]["weights_sha256"] == records.file_digest(ckpt / "model.safetensors") for fp in before)
    weights = load_file(ckpt / "model.safetensors")
    name = sorted(weights)[0]
    weights[name] = weights[name] + 1e-3  # "retrained": one tensor moved
    save_file(weights, ckpt / "model.safetensors")
    after = [Rollout(config)._fingerprint("libero_object", s) for s in (vanilla, pruned)]
    for old, new in zip(before, after, strict=True):
        assert all(records.fingerprint_id(a) != records.fingerprint_id(b) for a, b in zip(old, new, strict=True))
        assert {k: v for k, v in old[2].items() if k != "weights_sha256"} == {
            k: v for k, v in new[2].items() if k != "weights_sha256"}  # nothing else changed
    tiny = Rollout(RolloutConfig(model="tiny-oft", policies=["none"], out=tmp_path / "tiny"))
    assert "weights_sha256" not in tiny._fingerprint("libero_object", vanilla)[2]  # a name that says what runs


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _rollout_cmd(out: Path) -> list[str]:
    return ["examples/libero_rollout.py", "--model", OFT, "--suite", "libero_object", "--task-ids", "0",
            "--trials", "2", "--max-steps", "24", "--policy", "none", "budgeted", "--ratio", "0.875",
            "--ranker", "random", "--out", str(out), "--no-progress"]


def test_same_command_twice_and_two_accelerate_shards_give_identical_episodes(tmp_path):
    """Two in-process runs, then the same command under ``accelerate launch --num_processes 2``.

    Planted-bug check: seed the random ranker from the wall clock (``handle.reset(None)`` in
    ``run_episode``) and the digests of the pruned rows differ between runs.
    """
    pytest.importorskip("libero.libero", reason="LIBERO simulator not installed (pip install 'jnd-patch[libero]')")
    runs = []
    for name in ("first", "second"):
        run_rollouts(RolloutConfig(**ARGS, out=tmp_path / name))
        runs.append(_records(tmp_path / name))
    assert len(runs[0]) == 4 and runs[0] == runs[1]
    assert len({r["actions_sha256"] for r in runs[0].values()}) > 1  # the digest sees what was done
    assert {r["cpu"] for r in records.read_records(tmp_path / "first")} == {pages.cpu_model()}  # where they ran
    # accelerate's --cpu launcher starts one process (multi-CPU is left to mpirun); --multi_gpu starts two
    # through torch.distributed.run, with CUDA hidden, and HF_HOME keeps this machine's accelerate config out.
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
           "CUDA_VISIBLE_DEVICES": "", "HF_HOME": str(tmp_path / "hf")}
    launch = [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", "2",
              "--num_machines", "1", "--mixed_precision", "no", "--dynamo_backend", "no",
              "--num_cpu_threads_per_process", "1", "--main_process_port", str(_free_port())]
    done = subprocess.run([*launch, *_rollout_cmd(tmp_path / "sharded")], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-4000:]
    assert sorted(p.name for p in (tmp_path / "sharded").glob("episodes*.jsonl")) == [
        "episodes.shard0of2.jsonl", "episodes.shard1of2.jsonl"]
    merged = subprocess.run([sys.executable, *_rollout_cmd(tmp_path / "sharded"), "--merge"], cwd=ROOT, env=env,
                            capture_output=True, text=True, timeout=300)
    assert merged.returncode == 0 and "warning" not in merged.stdout, merged.stdout + merged.stderr
    sharded = _records(tmp_path / "sharded")
    assert sharded.keys() == runs[0].keys()
    for key, rec in runs[0].items():
        assert {k: v for k, v in sharded[key].items() if k != "key"} == {k: v for k, v in rec.items() if k != "key"}

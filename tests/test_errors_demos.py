"""LIBERO demonstration files that are torn, malformed or contradict each other: an error naming the file, the demo
and the key (``DemoFileError``), or a skip that is counted in the returned report and told in one
``DemoFileWarning``; nothing is dropped silently, and valid files give the same cache as before."""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from test_policies import TASK, _fake_result

from jnd_patch.errors import DemoFileError
from jnd_patch.libero import demos, hdf5
from jnd_patch.libero.hdf5 import DemoFileWarning
from jnd_patch.training import policy_data as bc_data
from jnd_patch.training.data import convert_libero_hdf5, describe_shards, read_libero_hdf5

h5py = pytest.importorskip("h5py")


def _write(root: Path, task=TASK, n: int = 4) -> Path:
    for i in range(n):
        demos.write_demo(demos.demo_file(root, task.name), task, _fake_result(i))
    return demos.demo_file(root, task.name)


def _set(path: Path, key: str, value: np.ndarray | None = None) -> None:
    """Replace (``value`` None: delete) ``data/<key>`` of a demonstration file."""
    with h5py.File(path, "a") as f:
        del f["data"][key]
        if value is not None:
            f["data"].create_dataset(key, data=value)


def _cache(root: Path, out: Path, **kw) -> bc_data.DemoCache:
    return bc_data.build_cache(root, out, views=kw.pop("views", 2), progress=kw.pop("progress", False), **kw)


@pytest.fixture
def demo_dir(tmp_path: Path) -> Path:
    (tmp_path / "demos").mkdir()
    _write(tmp_path / "demos")
    return tmp_path / "demos"


@pytest.fixture
def path(demo_dir: Path) -> Path:
    return demos.demo_file(demo_dir, TASK.name)


# ---- valid files -----------------------------------------------------------------------------
def test_valid_files_are_counted_and_warn_nothing(demo_dir: Path, tmp_path: Path, capsys) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error", DemoFileWarning)
        cache = _cache(demo_dir, tmp_path / "cache", progress=True)
        rows = read_libero_hdf5(demos.demo_file(demo_dir, TASK.name), views=2)
        assert len(list(rows)) == 48
    assert (cache.report.demos, cache.report.frames, cache.report.skipped) == (4, 48, {})
    assert "demonstrations: 4 kept (48 frames) from 1 file(s), 0 skipped" in capsys.readouterr().out
    assert rows.report.line() == cache.report.line()
    assert bc_data.load_cache(tmp_path / "cache").report is None  # only a build scans the files


def test_a_file_written_by_libero_needs_no_complete_mark(path: Path, tmp_path: Path) -> None:
    with h5py.File(path, "a") as f:
        del f["data"].attrs["source"]  # LIBERO's own files: no source, no 'complete' on any demo
        for name in f["data"]:
            del f["data"][name].attrs[hdf5.COMPLETE]
    with warnings.catch_warnings():
        warnings.simplefilter("error", DemoFileWarning)
        assert _cache(path.parent, tmp_path / "cache").report.demos == 4


# ---- torn files and torn demonstrations ------------------------------------------------------
def test_a_truncated_file_is_an_error_naming_it(path: Path, tmp_path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    pattern = rf"{path.name} does not open as HDF5 .*truncated \(a collection killed mid-write\).*records it anew"
    with pytest.raises(DemoFileError, match=pattern):
        _cache(path.parent, tmp_path / "cache")
    with pytest.raises(DemoFileError, match=pattern):
        read_libero_hdf5(path)
    with pytest.raises(DemoFileError, match=pattern):
        convert_libero_hdf5([path], tmp_path / "shards")


@pytest.mark.parametrize("mark", [None, False])
def test_a_torn_demo_is_skipped_counted_and_told(demo_dir: Path, path: Path, tmp_path: Path, mark) -> None:
    full = _cache(demo_dir, tmp_path / "full")
    with h5py.File(path, "a") as f:
        if mark is None:
            del f["data/demo_3"].attrs[hdf5.COMPLETE]  # the writer died before its last line
        else:
            f["data/demo_3"].attrs[hdf5.COMPLETE] = mark
    why = "no 'complete' attribute" if mark is None else "'complete' is False"
    with pytest.warns(DemoFileWarning, match=rf"3 kept \(36 frames\) from 1 file\(s\), 1 skipped \(1 torn\): "
                                             rf"{path.name}:demo_3 torn: {why}"):
        cache = _cache(demo_dir, tmp_path / "cache")
    assert cache.report.skipped == {f"{path.name}:demo_3": f"torn: {why}: its writer stopped before finishing it"}
    assert cache.num_episodes == 3 and len(cache.episode) == 36
    for name in ("actions", "proprio", "episode", "step"):  # the good demos give the cache they gave before
        np.testing.assert_array_equal(getattr(cache, name), getattr(full, name)[:36])
    np.testing.assert_array_equal(cache.frames, full.frames[:36])
    with pytest.warns(DemoFileWarning, match="1 torn"):
        assert len(list(read_libero_hdf5(path, demos=[2, 3]))) == 12
    with pytest.warns(DemoFileWarning, match="1 torn"):
        convert_libero_hdf5([path], tmp_path / "shards")
    assert describe_shards(tmp_path / "shards")["sources"][0]["skipped"] == cache.report.skipped


# ---- missing keys, wrong shapes and dtypes ---------------------------------------------------
@pytest.mark.parametrize("key, message", [
    ("demo_1/actions", r"demo_1 lacks 'actions' \(it has \["),
    ("demo_1/obs/eye_in_hand_rgb", r"demo_1/obs lacks 'eye_in_hand_rgb'"),
    ("demo_1/obs/gripper_states", r"demo_1/obs lacks the proprio state: needs ee_states \(or ee_pos \+ ee_ori\) and "
                                  r"gripper_states"),
    ("demo_1/obs", r"demo_1 lacks the obs/ group"),
])
def test_a_demo_missing_a_key_the_reader_needs_is_an_error(path: Path, tmp_path: Path, key: str, message: str) -> None:
    _set(path, key)
    with pytest.raises(DemoFileError, match=rf"{path.name}:{message}.*rerun python -m jnd_patch.libero.demos"):
        _cache(path.parent, tmp_path / "cache")


def test_each_reader_needs_only_what_it_reads(path: Path) -> None:
    _set(path, "demo_1/actions")  # the estimator's reader takes no actions
    _set(path, "demo_2/obs/eye_in_hand_rgb")  # nor a wrist view it is not asked for
    assert len(list(read_libero_hdf5(path, views=1))) == 48
    with pytest.raises(DemoFileError, match="demo_2/obs lacks 'eye_in_hand_rgb'"):
        read_libero_hdf5(path, views=2)


def test_the_eef_state_may_come_in_two_parts(demo_dir: Path, path: Path, tmp_path: Path) -> None:
    full = _cache(demo_dir, tmp_path / "full")
    _set(path, "demo_0/obs/ee_states")  # ee_pos + ee_ori remain: the same 8 values
    np.testing.assert_array_equal(_cache(demo_dir, tmp_path / "cache").proprio, full.proprio)
    _set(path, "demo_0/obs/ee_ori")
    with pytest.raises(DemoFileError, match="demo_0/obs lacks the proprio state"):
        _cache(demo_dir, tmp_path / "cache2")


@pytest.mark.parametrize("key, value, message", [
    ("demo_2/actions", np.zeros((12, 6)), r"demo_2/actions must be \(T, 7\) floats, got float64 \(12, 6\)"),
    ("demo_2/actions", np.zeros((12, 7), np.int64), r"demo_2/actions must be \(T, 7\) floats, got int64"),
    ("demo_2/obs/agentview_rgb", np.zeros((12, 32, 32, 3), np.float32),
     r"demo_2/obs/agentview_rgb must be \(T, H, W, 3\) uint8 frames, got float32 \(12, 32, 32, 3\)"),
    ("demo_2/obs/eye_in_hand_rgb", np.zeros((12, 32, 32), np.uint8),
     r"demo_2/obs/eye_in_hand_rgb must be \(T, H, W, 3\) uint8 frames, got uint8 \(12, 32, 32\)"),
    ("demo_2/obs/gripper_states", np.zeros((12, 3)), r"demo_2/obs/gripper_states must be \(T, 2\) floats"),
    ("demo_2/obs/ee_states", np.zeros((11, 6)), r"demo_2/obs: lengths disagree, \{'ee_states': 11, 'gripper_states'"),
    ("demo_2/actions", np.zeros((13, 7)), r"demo_2: lengths disagree, \{'obs/agentview_rgb': 12, .*'actions': 13"),
])
def test_wrong_shapes_and_dtypes_are_errors(path: Path, tmp_path: Path, key: str, value: np.ndarray,
                                            message: str) -> None:
    _set(path, key, value)
    with pytest.raises(DemoFileError, match=rf"{path.name}:{message}"):
        _cache(path.parent, tmp_path / "cache")


def test_a_group_in_place_of_a_dataset_and_odd_names_are_errors(path: Path, tmp_path: Path) -> None:
    _set(path, "demo_0/actions")
    with h5py.File(path, "a") as f:
        f.create_group("data/demo_0/actions")
    with pytest.raises(DemoFileError, match="demo_0 has a group, not a dataset, at 'actions'"):
        _cache(path.parent, tmp_path / "cache")
    with h5py.File(path, "a") as f:
        f.create_group("data/demo_final")
    with pytest.raises(DemoFileError, match=r"groups \['demo_final'\] under data/ are not named demo_<index>"):
        read_libero_hdf5(path)


# ---- non-finite and empty demonstrations -----------------------------------------------------
def test_non_finite_and_empty_demos_are_skipped_and_counted(path: Path, tmp_path: Path) -> None:
    actions = _fake_result(1)["data"]["actions"].copy()
    actions[5, 0] = np.nan
    _set(path, "demo_1/actions", actions)
    grip = _fake_result(2)["data"]["gripper_states"].copy()
    grip[0, 1] = np.inf
    _set(path, "demo_2/obs/gripper_states", grip)
    with h5py.File(path, "a") as f:  # demo_0 emptied: every dataset keeps its columns and no row
        g = f["data/demo_0"]
        for k in ["actions", *(f"obs/{k}" for k in g["obs"])]:
            arr = np.asarray(g[k])[:0]
            del g[k]
            g.create_dataset(k, data=arr)
    with pytest.warns(DemoFileWarning) as told:
        cache = _cache(path.parent, tmp_path / "cache")
    assert cache.report.line().endswith("1 kept (12 frames) from 1 file(s), 3 skipped (1 empty, 2 non-finite)")
    assert cache.report.skipped == {
        f"{path.name}:demo_0": "empty: 0 steps",
        f"{path.name}:demo_1": "non-finite: 1 NaN / inf value(s) in its actions",
        f"{path.name}:demo_2": "non-finite: 1 NaN / inf value(s) in its proprio states",
    }
    assert len(told) == 1 and "demo_1 non-finite" in str(told[0].message)
    with pytest.warns(DemoFileWarning, match=r"2 kept \(24 frames\) .* 2 skipped \(1 empty, 1 non-finite\)"):
        rows = read_libero_hdf5(path)  # the estimator's reader takes no actions: demo_1 is good data for it
    assert sorted({r.episode for r in rows}) == [1, 3]


def test_a_set_with_nothing_usable_is_an_error(path: Path, tmp_path: Path) -> None:
    with h5py.File(path, "a") as f:
        for name in f["data"]:
            f["data"][name].attrs[hdf5.COMPLETE] = False
    with pytest.warns(DemoFileWarning), pytest.raises(DemoFileError, match=r"no usable demonstrations in .*: "
                                                                           r"demonstrations: 0 kept .* 4 skipped"):
        _cache(path.parent, tmp_path / "cache")


# ---- instructions and tasks ------------------------------------------------------------------
def test_two_files_of_one_task_with_two_instructions_are_an_error(demo_dir: Path, tmp_path: Path) -> None:
    other = SimpleNamespace(**{**vars(TASK), "name": f"KITCHEN_SCENE1_{TASK.name}", "instruction": "pick up the soup"})
    second = _write(demo_dir, other, n=1)
    with pytest.warns(DemoFileWarning, match=rf"{second.name}: problem_info's instruction 'pick up the soup' is not "
                                             r"the one the file name spells"):
        with pytest.raises(DemoFileError, match=rf"{second.name} and .*{TASK.name}_demo.hdf5 are both task "
                                                rf"'{TASK.instruction}' but their instructions differ "
                                                rf"\('pick up the soup' vs '{TASK.instruction}'\): correct"):
            _cache(demo_dir, tmp_path / "cache")
    with pytest.warns(DemoFileWarning), pytest.raises(DemoFileError, match="instructions differ"):
        convert_libero_hdf5(sorted(demo_dir.glob("*.hdf5")), tmp_path / "shards")


def test_an_instruction_its_name_does_not_spell_is_read_and_warned_about(path: Path, tmp_path: Path) -> None:
    with h5py.File(path, "a") as f:
        f["data"].attrs["problem_info"] = json.dumps({"language_instruction": "pick up the ketchup"})
    with pytest.warns(DemoFileWarning, match=r"instruction 'pick up the ketchup' is not the one the file name spells "
                                             rf"\('{TASK.instruction}'\); reading it with 'pick up the ketchup'"):
        cache = _cache(path.parent, tmp_path / "cache")
    assert set(cache.instructions) == {"pick up the ketchup"}
    with warnings.catch_warnings():
        warnings.simplefilter("error", DemoFileWarning)  # an instruction passed in is not checked against the name
        assert next(read_libero_hdf5(path, instruction="x")).instruction == "x"


def test_a_problem_info_that_is_no_json_object_is_an_error(path: Path, tmp_path: Path) -> None:
    with h5py.File(path, "a") as f:
        f["data"].attrs["problem_info"] = "{language_instruction: soup"
    with pytest.raises(DemoFileError, match=r"data.attrs\['problem_info'\] is not a JSON object"):
        _cache(path.parent, tmp_path / "cache")


_HOLD = """
import sys, time, h5py
with h5py.File(sys.argv[1], "a"):
    print("held", flush=True)
    time.sleep(float(sys.argv[2]))
"""


def _hold(path: Path, seconds: float):
    """Another process holding ``path`` open, as a second takeover shard does while it writes."""
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-c", _HOLD, str(path), str(seconds)], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    return p


def test_a_writer_waits_for_another_shards_hold_on_the_task_file(tmp_path: Path):
    # Two takeover shards append to the same task file; HDF5's lock refused the second opener with
    # BlockingIOError and killed that shard (seen in a real run). Planted: open with h5py.File(path, "a")
    # directly in write_demo again and this test fails with BlockingIOError.
    path = _write(tmp_path, n=1)
    holder = _hold(path, 1.5)
    demos.write_demo(path, TASK, _fake_result(1))
    assert holder.wait() == 0
    assert demos.existing_demos(path) == {0, 1}


def test_a_task_file_locked_too_long_is_a_clear_error(tmp_path: Path):
    path = _write(tmp_path, n=1)
    holder = _hold(path, 3.0)
    with pytest.raises(demos.JNDPatchError, match="locked by another process.*rerun"):
        with demos.open_for_append(path, wait_s=0.5):
            pass
    holder.wait()

"""Rendering only at query steps (``run_episode(render="query")``) changes nothing a run reads.

The gate on a stand-in environment (no simulator), then one short real LIBERO episode of the
shipped OFT checkpoint with and without the cut: actions, query images, proprio, success and steps
equal bit for bit, with a tenth of the renders; and two planted bugs that the same comparison
catches (toggling the observables' ``enabled`` flag, and a blank at a query step).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from shipped import SHIPPED

from jnd_patch import JNDPatchError
from jnd_patch.libero import protocol
from jnd_patch.libero.episode import run_episode
from jnd_patch.libero.render import RenderGate, camera_observables

CHECKPOINT = SHIPPED["oft"]
MAX_STEPS = 40  # 5 queries of the 8-action chunks
CAMERAS = (protocol.PRIMARY_CAMERA, protocol.WRIST_CAMERA)


# ---- the gate on a stand-in environment -----------------------------------------------------
class _Observable:
    """robosuite's Observable as far as the gate sees it: a sensor and the shape of its output."""

    def __init__(self, value: int) -> None:
        def sensor(obs_cache: dict) -> np.ndarray:
            return np.full((2, 2, 3), value, np.uint8)

        sensor.__modality__ = "image"
        self._sensor, self._data_shape, self.obs = sensor, (2, 2, 3), None


class _Env:
    """``env.env._observables`` like LIBERO's wrapper; ``step`` samples each camera ``samples`` times."""

    def __init__(self, samples: int = 1) -> None:
        self.env = SimpleNamespace(_observables={"a_image": _Observable(1), "b_image": _Observable(2),
                                                 "a_pos": _Observable(3)})
        self.samples = samples

    def step(self, action: list[float]) -> tuple:
        cams = camera_observables(self)
        for _ in range(self.samples):
            for o in cams.values():
                o.obs = o._sensor({})
        return {k: o.obs for k, o in cams.items()}, 0.0, False, {}


def test_gate_renders_read_cameras_only_in_read_steps_and_restores_the_sensors():
    env = _Env()
    originals = {k: o._sensor for k, o in env.env._observables.items()}
    with RenderGate(env, ["a_image"]) as gate:
        assert set(gate.sensors) == {"a_image", "b_image"}  # cameras only
        assert all(s.__modality__ == "image" for s in gate.sensors.values())
        closed, _, _, _ = gate.step([0.0], read=False)
        opened, _, _, _ = gate.step([0.0], read=True)
    assert not closed["a_image"].any() and not closed["b_image"].any()
    assert (opened["a_image"] == 1).all() and not opened["b_image"].any()  # b is never read: never rendered
    assert gate.sensors == {} and {k: o._sensor for k, o in env.env._observables.items()} == originals
    with RenderGate(env, ["a_image"], enabled=False) as gate:
        every, _, _, _ = gate.step([0.0], read=False)
    assert (every["a_image"] == 1).all() and (every["b_image"] == 2).all()


def test_gate_refuses_a_stale_read_and_an_unknown_camera():
    with RenderGate(_Env(samples=0), ["a_image"]) as gate, pytest.raises(JNDPatchError, match="stale"):
        gate.step([0.0], read=True)
    with pytest.raises(JNDPatchError, match="no camera observable"), RenderGate(_Env(), ["wrist_image"]):
        pass
    with RenderGate(SimpleNamespace(step=lambda a: "stepped"), ["a_image"]) as gate:  # a scripted stand-in
        assert gate.step([0.0], read=True) == "stepped"


# ---- one real episode, with and without the cut ---------------------------------------------
@pytest.fixture(scope="module")
def task():
    pytest.importorskip("libero.libero", reason="LIBERO simulator not installed (pip install 'jnd-patch[libero]')")
    from jnd_patch.libero import load_tasks

    (task,) = load_tasks("libero_object", [0])
    yield task
    task.close()


@pytest.fixture(scope="module")
def policy():
    from jnd_patch.families import load_policy

    return load_policy(str(CHECKPOINT))


def _episode(policy, task, render: str) -> dict:
    """One episode: its result, the actions sent, the raw camera frames, the query observations and
    the number of real camera renders after the reset."""
    seen: list = []
    out = {"actions": [], "raw": [], "renders": 0}
    reset = task.reset

    def counted_reset(trial: int) -> dict:
        obs = reset(trial)
        for o in camera_observables(task.env()).values():  # under the gate, which wraps what is there
            sensor = o._sensor

            def counted(obs_cache: dict, sensor=sensor) -> np.ndarray:
                out["renders"] += 1
                return sensor(obs_cache)

            counted.__modality__ = sensor.__modality__
            o._sensor = counted
        env = task.env()
        step = env.step

        def recorded(action: list[float]) -> tuple:
            out["actions"].append(np.array(action))
            obs = step(action)
            out["raw"].append({k: obs[0][k].copy() for k in CAMERAS})
            return obs

        env.step = recorded
        return obs

    task.reset = counted_reset
    try:
        out["result"] = run_episode(policy, task, 0, max_steps=MAX_STEPS, on_query=seen.append, render=render)
    finally:
        del task.reset
        del task.env().step
    out["seen"] = seen
    return out


@pytest.fixture(scope="module")
def episodes(policy, task) -> dict[str, dict]:
    return {render: _episode(policy, task, render) for render in ("every", "query")}


def test_the_cut_is_exact_on_a_real_episode(episodes):
    every, query = episodes["every"], episodes["query"]
    assert np.array_equal(np.stack(every["actions"]), np.stack(query["actions"]))
    assert (every["result"].success, every["result"].steps) == (query["result"].success, query["result"].steps)
    assert [o.step for o in every["seen"]] == [o.step for o in query["seen"]] == list(range(0, MAX_STEPS, 8))
    for a, b in zip(every["seen"], query["seen"], strict=True):
        assert all(np.array_equal(x, y) for x, y in zip(a.images, b.images, strict=True))
        assert np.array_equal(a.proprio, b.proprio)
    read = [protocol.WAIT_STEPS - 1] + [protocol.WAIT_STEPS + s - 1 for s in range(8, MAX_STEPS, 8)]
    for i in read:  # the raw frames of the read steps too; the others are blank under the cut
        assert all(np.array_equal(every["raw"][i][k], query["raw"][i][k]) for k in CAMERAS)
    assert not query["raw"][0][protocol.PRIMARY_CAMERA].any() and every["raw"][0][protocol.PRIMARY_CAMERA].any()
    steps = protocol.WAIT_STEPS + MAX_STEPS
    assert every["renders"] == 2 * steps and query["renders"] == 2 * len(read)


def test_planted_bugs_change_the_frames(episodes, task):
    """The comparison above can fail: the two wrong ways of cutting the renders give another frame
    at the first query (the last wait step), while the simulator state is the same.

    * ``modify_observable(name, "enabled", ...)``: disable the cameras for the first wait steps and
      enable them for the last one; ``set_enabled`` resets the timer but not the ``_sampled`` flag,
      so the read step returns a blank frame (NOTES.md section 9);
    * the gate closed at the read step (``read=False``): a blank frame.
    """
    reference = episodes["every"]["raw"][protocol.WAIT_STEPS - 1]
    frames = []
    for bug in ("enabled", "closed"):
        task.reset(0)
        env = task.env()
        with RenderGate(env, CAMERAS, enabled=bug == "closed") as gate:
            for i in range(protocol.WAIT_STEPS):
                last = i == protocol.WAIT_STEPS - 1
                if bug == "enabled":
                    for k in CAMERAS:
                        env.env.modify_observable(k, "enabled", last)
                obs, _, _, _ = gate.step(list(protocol.DUMMY_ACTION), read=False)
        frames.append(obs)
        assert np.array_equal(obs["robot0_eef_pos"], episodes["every"]["seen"][0].proprio[:3])  # same state
    for obs in frames:
        assert not any(np.array_equal(obs[k], reference[k]) for k in CAMERAS)

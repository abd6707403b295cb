"""The parts the patch handle drives: frame capture, estimator fitting, the paradigm's resolved layers."""

import pytest
import torch

import jnd_patch
from jnd_patch import EstimatorConfig, InputError, JNDEstimator, JNDPatchError, VisualLayout
from jnd_patch.estimators.fit import fit_estimator
from jnd_patch.frames import FrameCapture
from jnd_patch.testing import random_pixel_values

LAYOUT = VisualLayout()
TWO_VIEWS = VisualLayout(views=2, backbone="openvla_oft")


def test_frame_capture_takes_the_given_frame_first_and_resets_all_three():
    capture = FrameCapture(LAYOUT)
    pv, frame = random_pixel_values(0), torch.rand(3, 224, 224)
    capture.take_pixel_values(pv)
    capture.set_frame(frame)
    assert capture.pending and torch.equal(capture.take()[0], frame)  # set_frame wins over pixel_values
    assert torch.equal(capture.last[0], frame) and capture.given is None
    assert torch.allclose(capture.take(), LAYOUT.frames(pv))  # then the pixel_values
    assert not capture.pending and capture.take() is None and capture.last is None
    capture.set_frame(frame)
    capture.drop_pending()  # a step that is not planned: nothing pending, the last frames stay
    assert not capture.pending
    capture.take_pixel_values(pv)
    capture.take()
    capture.set_frame(frame)
    capture.reset()
    assert (capture.pixel_values, capture.given, capture.last) == (None, None, None)


def test_frame_capture_checks_where_frames_enter():
    capture = FrameCapture(LAYOUT)
    capture.set_frame(torch.rand(3, 224, 224))
    with pytest.raises(InputError):
        capture.set_frame(torch.full((3, 224, 224), float("nan")))
    assert capture.given is None  # a refused frame does not leave the earlier one behind
    with pytest.raises(InputError, match="pixel_values"):
        capture.take_pixel_values(random_pixel_values(0, size=112))
    assert capture.pixel_values is None


def _estimator(views: int, **config) -> JNDEstimator:
    return JNDEstimator(EstimatorConfig(dim=64, views=views, reduction=8, backbone="openvla_oft", **config)).eval()


def test_fit_estimator_cuts_to_the_compressed_views_and_leaves_the_callers_alone():
    est = _estimator(2)
    cpu = torch.device("cpu")
    assert fit_estimator(None, TWO_VIEWS, None, 64, cpu) is None
    assert fit_estimator(est, TWO_VIEWS, None, 64, cpu) is est  # fits as it is, on the model's device
    primary = fit_estimator(est, TWO_VIEWS, (1,), 64, cpu)
    assert primary.config.views == 1 and primary.views[0] is est.views[1] and est.config.views == 2
    assert fit_estimator(_estimator(1), TWO_VIEWS, (0,), 64, cpu).config.views == 1  # already one view's


@pytest.mark.parametrize(("estimator", "views", "message"), [
    ("not an estimator", None, "estimator must be a jnd_patch.JNDEstimator"),
    (_estimator(1), None, r"1 view\(s\) of grid \(16, 16\) != the 2 compressed view\(s\)"),
    (JNDEstimator(EstimatorConfig(dim=32, views=2, reduction=8)), None, "feature width 32 != model hidden size 64"),
])
def test_fit_estimator_refuses_what_does_not_fit(estimator, views, message):
    with pytest.raises(JNDPatchError, match=message):
        fit_estimator(estimator, TWO_VIEWS, views, 64, torch.device("cpu"))


def test_fit_estimator_refuses_views_left_untrained():
    """An estimator trained with --views 0 keeps view 1 at its random initial weights (the first version
    scored the wrist view with them, without a word)."""
    cpu = torch.device("cpu")
    half = _estimator(2, training={"views_trained": [0]})
    with pytest.raises(JNDPatchError, match=r"trained on view\(s\) \[0\] only.*view\(s\) \[1\].*compress_views=\(0,\)"):
        fit_estimator(half, TWO_VIEWS, None, 64, cpu)
    assert fit_estimator(half, TWO_VIEWS, (0,), 64, cpu).views[0] is half.views[0]
    assert fit_estimator(_estimator(2, training={"views_trained": [0, 1]}), TWO_VIEWS, None, 64, cpu) is not None


def test_fit_estimator_refuses_nan_weights():
    est = _estimator(2)
    with torch.no_grad():
        est.views[0].head.bias[0] = float("nan")
    with pytest.raises(JNDPatchError, match=r"estimator parameters hold NaN / inf \(views.0.head.bias\)"):
        fit_estimator(est, TWO_VIEWS, None, 64, torch.device("cpu"))
    assert fit_estimator(est, TWO_VIEWS, (1,), 64, torch.device("cpu")).config.views == 1  # the cut view is finite


@pytest.mark.parametrize(("policy", "fields"), [
    ("strict_guarded", {"layers": (1, 2, 3, 4), "protect_layer": 6, "schedule_from": 1, "prune_layer": -1}),
    ("budgeted", {"layers": (), "protect_layer": -1, "schedule_from": 0, "prune_layer": 1}),
])
def test_each_paradigm_resolves_its_own_layers(vla, estimator, policy, fields):
    """12 layers: the reference's 2, 6, 9, 11 -> 1, 2, 3, 4, 15 -> 6, 3 -> 1; the others keep the plan's "none"."""
    with jnd_patch.apply(vla, estimator, policy=policy) as handle:
        resolved = handle.paradigm.resolved
        assert {name: getattr(resolved, name) for name in fields} == fields

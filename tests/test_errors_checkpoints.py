"""BC policy checkpoints that are broken or contradict themselves: ``CheckpointError`` naming the file, the field
and the fix, raised before anything is allocated; a good copy loads and predicts exactly as the shipped one."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from shipped import SHIPPED, all_shipped

from jnd_patch.errors import CheckpointError, JNDPatchError
from jnd_patch.families.loading import load_policy
from jnd_patch.families.policies import BCOFT, FAMILIES, load_bc_policy

pytestmark = pytest.mark.skipif(not all_shipped(),
                                reason="no shipped checkpoints in this checkout")


def _copy(tmp_path: Path, family: str) -> Path:
    """A tmp copy of a shipped checkpoint's config.json and model.safetensors (the shipped files stay untouched)."""
    out = tmp_path / f"bc-{family}"
    out.mkdir()
    for name in ("config.json", "model.safetensors"):
        shutil.copyfile(SHIPPED[family] / name, out / name)
    return out


def _edit(path: Path, **changes) -> dict:
    cfg = json.loads((path / "config.json").read_text())
    for key, value in changes.items():
        if value is None:
            del cfg[key]
        else:
            cfg[key] = value
    (path / "config.json").write_text(json.dumps(cfg))
    return cfg


@pytest.fixture
def oft(tmp_path: Path) -> Path:
    return _copy(tmp_path, "oft")


@pytest.fixture
def openvla(tmp_path: Path) -> Path:
    return _copy(tmp_path, "openvla")


@pytest.mark.parametrize("family", ["oft", "openvla"])
def test_a_copy_loads_and_predicts_exactly_as_the_shipped_checkpoint(tmp_path: Path, family: str) -> None:
    copy = load_policy(str(_copy(tmp_path, family)))
    shipped = load_policy(str(SHIPPED[family]))
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (224, 224, 3), dtype=np.uint8) for _ in range(shipped.views)]
    proprio = rng.normal(size=8) if shipped.uses_proprio else None
    text = shipped.model.provenance["data"]["instructions"][0]
    np.testing.assert_array_equal(copy.predict(images, text, proprio), shipped.predict(images, text, proprio))


# ---- the weights file ------------------------------------------------------------------------
def test_a_missing_weights_file_is_named(oft: Path) -> None:
    (oft / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match=r"bc-oft has no model.safetensors; restore the file"):
        load_bc_policy(oft)


def test_a_pickle_only_checkpoint_is_refused(oft: Path) -> None:
    (oft / "model.safetensors").unlink()
    torch.save({"w": torch.zeros(2)}, oft / "pytorch_model.bin")
    with pytest.raises(CheckpointError, match=r"has \['pytorch_model.bin'\] but no model.safetensors: jnd-patch "
                                              r"loads no pickle .*safetensors.torch.save_file"):
        load_bc_policy(oft)


@pytest.mark.parametrize("zipped", [True, False])
def test_a_pickle_named_model_safetensors_is_refused(oft: Path, zipped: bool) -> None:
    torch.save({"w": torch.zeros(2)}, oft / "model.safetensors", _use_new_zipfile_serialization=zipped)
    with pytest.raises(CheckpointError, match=r"model.safetensors is a pickle \(torch.save\), not safetensors"):
        load_bc_policy(oft)


def test_a_safetensors_header_length_ending_in_0x80_is_not_taken_for_a_pickle(tmp_path: Path) -> None:
    """The shipped OFT weights' header is 0x3080 bytes long: its first byte is pickle's PROTO opcode.
    Planted bug, reproducible: test the first byte alone (the old check) and ``keep=4`` above fails."""
    from jnd_patch.families.policies import _pickled

    assert not _pickled((0x0280).to_bytes(8, "little") + b"{")  # PROTO and protocol 2, then a JSON header
    assert not _pickled(b"\x800\x00\x00")  # the shipped file cut to 4 bytes
    for zipped in (True, False):
        torch.save({"w": torch.zeros(2)}, tmp_path / "p.pt", _use_new_zipfile_serialization=zipped)
        assert _pickled((tmp_path / "p.pt").read_bytes()[:9])


@pytest.mark.parametrize("keep", [4, 100, 0.5, -1])
def test_a_truncated_weights_file_is_named(oft: Path, keep: float) -> None:
    data = (oft / "model.safetensors").read_bytes()
    cut = int(len(data) * keep) if isinstance(keep, float) else keep
    (oft / "model.safetensors").write_bytes(data[:cut])
    with pytest.raises(CheckpointError, match=r"model.safetensors is truncated or no safetensors file .*restore"):
        load_bc_policy(oft)


# ---- config fields ----------------------------------------------------------------------------
@pytest.mark.parametrize("changes, message", [
    ({"hidden": "64"}, r"config.json field 'hidden' must be an integer, got '64' \(str\); set it to the value"),
    ({"hidden": 64.0}, r"config.json field 'hidden' must be an integer, got 64.0 \(float\)"),
    ({"layers": True}, r"config.json field 'layers' must be an integer, got True \(bool\)"),
    ({"layers": 0}, r"config.json field 'layers' must be in 1..128, got 0"),
    ({"channels": -32}, r"config.json field 'channels' must be in 1..4096, got -32"),
    ({"heads": [2]}, r"config.json field 'heads' must be an integer, got \[2\] \(list\)"),
    ({"heads": 3}, r"fields 'hidden' \(64\), 'heads' \(3\) and 'kv_heads' \(1\): heads must divide hidden"),
    ({"kv_heads": 2, "heads": 1}, r"heads must divide hidden and kv_heads heads"),
])
def test_a_config_field_of_the_wrong_type_or_range_is_named(oft: Path, changes: dict, message: str) -> None:
    _edit(oft, **changes)
    with pytest.raises(CheckpointError, match=message):
        load_bc_policy(oft)


def test_a_huge_config_fails_fast_and_allocates_nothing(oft: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _edit(oft, hidden=10**7)

    def never(*args, **kwargs):
        pytest.fail("the model was built for a config that had to be refused")

    monkeypatch.setattr(BCOFT, "from_pretrained", classmethod(never))
    t0 = time.perf_counter()
    with pytest.raises(CheckpointError, match=r"config.json field 'hidden' must be in 1..16384, got 10000000"):
        load_bc_policy(oft)
    assert time.perf_counter() - t0 < 2.0


@pytest.mark.parametrize("changes, message", [
    ({"hidden": 128}, r"config.json field 'hidden' is 128 but .*model.safetensors was saved with 64; set it back"),
    ({"layers": 3}, r"config.json field 'layers' is 3 but .*model.safetensors was saved with 8"),
    ({"intermediate": 512}, r"field 'intermediate' is 512 but .* saved with 256"),
    ({"channels": 16}, r"field 'channels' is 16 but .* saved with 32"),
    ({"vision_dim": 64}, r"field 'vision_dim' is 64 but .* saved with 128"),
    ({"heads": 4}, r"fields 'heads' \(4\) and 'kv_heads' \(1\) do not fit .*k_proj.weight has 32 rows"),
])
def test_a_config_that_disagrees_with_its_weights_names_the_field(oft: Path, monkeypatch: pytest.MonkeyPatch,
                                                                   changes: dict, message: str) -> None:
    _edit(oft, **changes)
    monkeypatch.setattr(BCOFT, "from_pretrained", classmethod(lambda *a, **k: pytest.fail("built before the check")))
    with pytest.raises(CheckpointError, match=message):
        load_bc_policy(oft)


# ---- statistics and provenance ----------------------------------------------------------------
@pytest.mark.parametrize("field", ["action_stats", "proprio_stats"])
def test_missing_statistics_are_named(oft: Path, field: str) -> None:
    _edit(oft, **{field: None})
    with pytest.raises(CheckpointError, match=rf"config.json has no field '{field}': the policy would un-normalise"):
        load_bc_policy(oft)


def test_an_openvla_checkpoint_needs_no_proprio_statistics(openvla: Path) -> None:
    assert "proprio_stats" not in json.loads((openvla / "config.json").read_text())
    assert load_bc_policy(openvla).proprio_norm is None


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_statistics_name_the_file_and_field(openvla: Path, value: float) -> None:
    cfg = json.loads((openvla / "config.json").read_text())
    cfg["action_stats"]["q99"][2] = value
    _edit(openvla, action_stats=cfg["action_stats"])
    with pytest.raises(CheckpointError, match=r"bc-openvla/config.json field 'action_stats': q01 / q99 hold NaN"):
        load_bc_policy(openvla)


@pytest.mark.parametrize("stats, message", [
    ({"q01": [0.0] * 7}, r"field 'proprio_stats': need numeric q01 and q99"),
    ({"q01": [0.0] * 6, "q99": [1.0] * 6}, r"field 'proprio_stats' has 6 values per bound, the oft family needs 8"),
    ({"q01": ["a"] * 8, "q99": [1.0] * 8}, r"field 'proprio_stats': need numeric q01 and q99"),
    ([0.0] * 8, r"field 'proprio_stats': need numeric q01 and q99"),
])
def test_malformed_statistics_are_named(oft: Path, stats, message: str) -> None:
    _edit(oft, proprio_stats=stats)
    with pytest.raises(CheckpointError, match=message):
        load_bc_policy(oft)


def test_a_provenance_of_another_layout_is_refused(oft: Path) -> None:
    """Each place the provenance names the family is checked, the older key ``layout`` too."""
    cfg = _edit(oft, **{"jnd_patch.policy": "openvla"})
    with pytest.raises(CheckpointError, match=r"provenance.family is 'oft' but jnd_patch.policy is 'openvla'"):
        load_bc_policy(oft)
    cfg["provenance"]["family"] = "openvla"
    _edit(oft, provenance=cfg["provenance"])
    with pytest.raises(CheckpointError, match=r"provenance.config.family is 'oft' but jnd_patch.policy is 'openvla'"):
        load_bc_policy(oft)
    cfg["provenance"]["config"]["family"] = "openvla"
    cfg["provenance"]["layout"] = "oft"  # a checkpoint written before the rename
    _edit(oft, provenance=cfg["provenance"])
    with pytest.raises(CheckpointError, match=r"provenance.layout is 'oft' but jnd_patch.policy is 'openvla'"):
        load_bc_policy(oft)


# ---- one family's weights under the other's config --------------------------------------------
SIZE = ("hidden", "layers", "heads", "kv_heads", "intermediate", "channels", "vision_dim")


def _weights_of(dst: Path, family: str) -> None:
    """``family``'s shipped weights into ``dst``, its config given their sizes: only the family differs."""
    shutil.copyfile(SHIPPED[family] / "model.safetensors", dst / "model.safetensors")
    sizes = json.loads((SHIPPED[family] / "config.json").read_text())
    _edit(dst, **{k: sizes[k] for k in SIZE})


def test_openvla_weights_under_an_oft_config_are_named(oft: Path) -> None:
    _weights_of(oft, "openvla")
    with pytest.raises(CheckpointError, match=r"names family 'oft' but .*model.safetensors holds weights of the "
                                              r"'openvla' family \(without action_head. / proprio_projector. "):
        load_bc_policy(oft)


def test_oft_weights_under_an_openvla_config_are_named(openvla: Path) -> None:
    _weights_of(openvla, "oft")
    with pytest.raises(CheckpointError, match=r"names family 'openvla' but .* holds weights of the 'oft' family"):
        load_policy(str(openvla))  # through the one loader, as a user calls it


def test_a_weights_file_missing_a_tensor_is_refused_not_left_random(openvla: Path) -> None:
    from safetensors.torch import load_file, save_file

    tensors = load_file(openvla / "model.safetensors")
    del tensors["projector.fc2.bias"]
    save_file(tensors, openvla / "model.safetensors")
    with pytest.raises(CheckpointError, match=r"model.safetensors does not fit .*config.json: .*projector.fc2.bias"):
        load_bc_policy(openvla)


# ---- the config file itself -------------------------------------------------------------------
def test_an_unreadable_or_unknown_config_is_named(oft: Path) -> None:
    (oft / "config.json").write_text('{"jnd_patch.policy": "oft", ')
    with pytest.raises(CheckpointError, match=r"config.json is not readable JSON"):
        load_bc_policy(oft)
    with pytest.raises(JNDPatchError, match=r"config.json is not readable JSON"):  # through the one loader
        load_policy(str(oft))
    (oft / "config.json").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(CheckpointError, match=r"config.json is not readable JSON"):
        load_bc_policy(oft)
    (oft / "config.json").write_text(json.dumps(["oft"]))
    with pytest.raises(CheckpointError, match=r"config.json must hold a JSON object, got list"):
        load_bc_policy(oft)
    (oft / "config.json").write_text(json.dumps({"jnd_patch.policy": "pi0"}))
    with pytest.raises(CheckpointError, match=r"names family 'pi0'; expected one of \['oft', 'openvla'\]"):
        load_bc_policy(oft)
    (oft / "config.json").unlink()
    with pytest.raises(CheckpointError, match=r"bc-oft has no config.json"):
        load_bc_policy(oft)
    assert set(FAMILIES) == {"oft", "openvla"}

"""Model files: what they record, and that no altered, truncated or foreign file is trusted.

Files with a *matching* hash but wrong contents (as a future or foreign writer could make)
are forged with :class:`_Forged`, which hands ``save_module`` any architecture and tensors.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from safetensors.torch import save_file

from stlsynth.checkpoints import (
    checkpoint_meta,
    content_digest,
    load_module,
    restore_optimizer,
    save_module,
)
from stlsynth.errors import StlsynthError
from stlsynth.models import Controller, DeepSetsClassifier, Model, RNNController

META = {"epoch": 3, "config_hash": "abc", "log": [{"loss": 0.5}]}


class _Forged(torch.nn.Module):
    """A module that saves the architecture and state it is given."""

    def __init__(self, arch: dict, state: dict):
        super().__init__()
        self._arch, self._state = arch, state

    def architecture(self) -> dict:
        return self._arch

    def state_dict(self, *args, **kwargs) -> dict:
        return self._state


def _controller(hidden: int = 4) -> tuple[RNNController, torch.optim.Adam]:
    torch.manual_seed(0)
    ctl = RNNController(5, 2, (-2.0, -10.0), (2.0, 10.0), hidden=hidden)
    opt = torch.optim.Adam(ctl.parameters(), lr=1e-2)
    x, p = torch.randn(3, 5), torch.rand(3, 2, 3)
    u, _ = ctl.step(x, p, ctl.initial_state(x, p))
    u.sum().backward()
    opt.step()  # an optimiser with state to save
    return ctl, opt


@pytest.fixture
def saved(tmp_path) -> Path:
    ctl, opt = _controller()
    path = tmp_path / "cluster-1.safetensors"
    save_module(path, ctl, META, opt)
    return path


def _header(data: bytes) -> tuple[int, dict]:
    """Data region start and the JSON header of safetensors bytes, read by hand."""
    n = int.from_bytes(data[:8], "little")
    return 8 + n, json.loads(data[8 : 8 + n])


_DTYPES = {"F32": "float32", "F64": "float64", "I64": "int64", "BOOL": "bool"}


def _reference_digest(data: bytes) -> str:
    """The documented recipe, computed from the raw bytes of the file."""
    start, header = _header(data)
    meta = header.pop("__metadata__")
    h = hashlib.sha256()

    def field(b: bytes) -> None:
        h.update(len(b).to_bytes(8, "little") + b)

    for b in (b"stlsynth checkpoint v1", meta["architecture"].encode(), meta["meta"].encode()):
        field(b)
    for name in sorted(header):
        e = header[name]
        lo, hi = e["data_offsets"]
        for b in (name.encode(), _DTYPES[e["dtype"]].encode(), json.dumps(e["shape"]).encode()):
            field(b)
        field(data[start + lo : start + hi])
    return h.hexdigest()


def _rewrite(path: Path, tensors: dict, metadata: dict) -> None:
    save_file(tensors, str(path), metadata=metadata)


def _contents(path: Path) -> tuple[dict, dict]:
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        return {k: f.get_tensor(k) for k in f.keys()}, f.metadata()


def test_model_file_records_architecture_meta_and_the_sha256_of_its_contents(saved):
    data = saved.read_bytes()
    meta = _header(data)[1]["__metadata__"]
    assert json.loads(meta["architecture"])["kind"] == "RNNController"
    assert json.loads(meta["architecture"])["hidden"] == 4
    assert json.loads(meta["meta"]) == META
    assert meta["sha256"] == _reference_digest(data)
    assert (
        content_digest(meta["architecture"], meta["meta"], _contents(saved)[0]) == (meta["sha256"])
    )
    assert [p.name for p in saved.parent.iterdir()] == [saved.name]  # no temporary left


def test_load_returns_the_saved_weights_meta_and_optimizer_state(saved):
    ctl, opt = _controller()
    module, meta, optim = load_module(saved, kind=RNNController)
    assert meta == META
    assert module.architecture() == ctl.architecture()
    for (k, a), b in zip(ctl.state_dict().items(), module.state_dict().values(), strict=True):
        assert torch.equal(a, b), k
    want = opt.state_dict()["state"]
    assert sorted(optim) == sorted(f"{p}.{k}" for p in want for k in want[p])
    assert torch.equal(optim["0.exp_avg"], want[0]["exp_avg"])


def test_load_refuses_random_bytes_written_into_a_tensor(saved):
    data = bytearray(saved.read_bytes())
    start, header = _header(bytes(data))
    lo, _ = header["model.out.weight"]["data_offsets"]
    data[start + lo : start + lo + 16] = np.random.default_rng(0).bytes(16)
    saved.write_bytes(bytes(data))
    with pytest.raises(StlsynthError, match=r"cluster-1\.safetensors.*corrupt: the sha256"):
        load_module(saved)


@settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(where=st.floats(0, 1, exclude_max=True), xor=st.integers(1, 255))
def test_any_changed_byte_is_refused_or_changes_nothing(saved, where, xor):
    """Never a traceback, never different contents: a change the file format ignores (a
    padding space made another blank) may load, and then loads what was saved."""
    original = saved.read_bytes()
    data = bytearray(original)
    data[int(where * len(data))] ^= xor
    copy = saved.with_name("changed.safetensors")
    copy.write_bytes(bytes(data))
    try:
        module, meta, optim = load_module(copy)
    except StlsynthError as err:
        assert "changed.safetensors" in str(err) and "\n" not in str(err)
        return
    finally:
        assert isinstance(checkpoint_meta(copy), dict)  # the header reader never raises
    ref, ref_meta, ref_optim = load_module(saved)
    assert meta == ref_meta and module.architecture() == ref.architecture()
    for a, b in zip(ref.state_dict().values(), module.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    assert all(torch.equal(ref_optim[k], optim[k]) for k in ref_optim)


def test_load_refuses_a_file_cut_short_at_any_length(saved):
    data = saved.read_bytes()
    start = _header(data)[0]
    cut = saved.with_name("cut.safetensors")
    for n in [*range(10), start - 1, start, start + 1, *range(start + 5, len(data), 997)]:
        cut.write_bytes(data[:n])
        why = "too short" if n < 8 else "truncated"
        with pytest.raises(StlsynthError, match=rf"cut\.safetensors.*{why}"):
            load_module(cut)


def test_load_refuses_a_dropped_tensor(saved):
    tensors, metadata = _contents(saved)
    del tensors["model.out.weight"]
    _rewrite(saved, tensors, metadata)
    with pytest.raises(StlsynthError, match="corrupt"):
        load_module(saved)


def test_load_names_a_missing_or_extra_tensor_even_when_the_hash_matches(tmp_path):
    ctl, _ = _controller()
    state = dict(ctl.state_dict())
    del state["out.weight"]
    state["bogus"] = torch.zeros(2)
    path = tmp_path / "m.safetensors"
    save_module(path, _Forged(ctl.architecture(), state), META)
    with pytest.raises(
        StlsynthError,
        match=r"does not match its tensors: missing model\.out\.weight; extra model\.bogus",
    ):
        load_module(path)


def test_load_refuses_an_architecture_that_does_not_match_the_tensors(tmp_path):
    small, _ = _controller(hidden=4)
    arch = {**small.architecture(), "hidden": 8}
    path = tmp_path / "m.safetensors"
    save_module(path, _Forged(arch, small.state_dict()), META)
    # An LSTM of 4 units has biases of 4 * 4 entries; one of 8 needs 32. The first three
    # of the five tensors that differ (the cell's four, out.weight) are named.
    with pytest.raises(
        StlsynthError,
        match=r"does not match its tensors: model\.cell\.bias_hh is torch\.float32 \[16\], "
        r"the architecture needs torch\.float32 \[32\]; .*; and 2 more$",
    ):
        load_module(path)


def test_load_refuses_an_architecture_that_cannot_be_built(tmp_path):
    ctl, _ = _controller()
    path = tmp_path / "m.safetensors"
    save_module(path, _Forged({**ctl.architecture(), "colour": "red"}, ctl.state_dict()), META)
    with pytest.raises(StlsynthError, match="RNNController architecture cannot be built"):
        load_module(path)


@pytest.mark.parametrize("entry", ["meta", "architecture"])
def test_load_refuses_a_header_without_meta_or_architecture(saved, entry):
    tensors, metadata = _contents(saved)
    del metadata[entry]
    _rewrite(saved, tensors, metadata)
    with pytest.raises(StlsynthError, match=f"not a model file written by stlsynth .*'{entry}'"):
        load_module(saved)
    assert checkpoint_meta(saved) == ({} if entry == "meta" else META)  # unverified read


def test_load_refuses_an_edited_kind_in_the_header(saved):
    data = saved.read_bytes()
    assert data.count(b"RNNController") == 1
    saved.write_bytes(data.replace(b"RNNController", b"RNNControllez"))
    with pytest.raises(StlsynthError, match="corrupt"):
        load_module(saved)


def test_load_refuses_an_unknown_kind_even_when_the_hash_matches(tmp_path):
    ctl, _ = _controller()
    path = tmp_path / "m.safetensors"
    save_module(path, _Forged({"kind": "Transformer", "layers": 2}, ctl.state_dict()), META)
    with pytest.raises(StlsynthError, match="unknown kind of model 'Transformer'"):
        load_module(path)


def test_load_refuses_a_controller_where_a_classifier_is_expected(saved, tmp_path):
    clf_path = tmp_path / "classifier.safetensors"
    save_module(clf_path, DeepSetsClassifier(5, 2, hidden_a=(4,), hidden_b=(4,)), META)
    assert isinstance(load_module(clf_path, kind=DeepSetsClassifier)[0], DeepSetsClassifier)
    shutil.copy(saved, clf_path)  # the two files swapped
    with pytest.raises(
        StlsynthError,
        match=r"classifier\.safetensors': holds a RNNController, not the DeepSetsClassifier",
    ):
        load_module(clf_path, kind=DeepSetsClassifier)
    with pytest.raises(TypeError, match="kind must be a model class"):
        load_module(saved, kind=torch.nn.Linear)
    with pytest.raises(TypeError, match="kind must be a model class"):
        load_module(saved, kind="RNNController")


def test_load_with_a_base_class_accepts_any_kind_below_it(saved, tmp_path):
    assert type(load_module(saved, kind=Controller)[0]) is RNNController
    assert type(load_module(saved, kind=Model)[0]) is RNNController
    clf_path = tmp_path / "classifier.safetensors"
    save_module(clf_path, DeepSetsClassifier(5, 2, hidden_a=(4,), hidden_b=(4,)), META)
    with pytest.raises(StlsynthError, match="holds a DeepSetsClassifier, not the Controller"):
        load_module(clf_path, kind=Controller)


def test_load_refuses_a_file_written_without_an_integrity_hash(saved):
    tensors, metadata = _contents(saved)
    del metadata["sha256"]  # as every file written before the hash existed
    _rewrite(saved, tensors, metadata)
    with pytest.raises(StlsynthError, match=r"written without an integrity hash.*train it again"):
        load_module(saved)
    assert checkpoint_meta(saved) == META  # its progress can still be read


@pytest.mark.parametrize(
    ("data", "why"),
    [
        (b"not a safetensors file", "declare a header of"),
        (b"\x02\x00\x00\x00\x00\x00\x00\x00[]", "not a JSON object"),
        (b"\x03\x00\x00\x00\x00\x00\x00\x00{x}", "not JSON"),
        (b"", "too short"),
    ],
)
def test_load_refuses_files_that_are_not_safetensors(tmp_path, data, why):
    path = tmp_path / "x.safetensors"
    path.write_bytes(data)
    with pytest.raises(StlsynthError, match=f"x.safetensors.*not a safetensors file.*{why}"):
        load_module(path)
    assert checkpoint_meta(path) == {}


def test_restore_optimizer_refuses_state_that_does_not_fit_the_parameters(saved):
    ctl, _ = _controller()
    _, _, optim = load_module(saved)
    opt = torch.optim.Adam(ctl.parameters())
    restore_optimizer(opt, optim, saved)
    assert torch.equal(opt.state_dict()["state"][0]["exp_avg"], optim["0.exp_avg"])
    bad = [
        ({**optim, "0.exp_avg": torch.zeros(3)}, "has shape \\[3\\]"),
        ({**optim, "99.exp_avg": torch.zeros(3)}, "names no parameter"),
        ({k: v for k, v in optim.items() if k != "1.exp_avg_sq"}, "other keys"),
    ]
    for tensors, why in bad:
        with pytest.raises(StlsynthError, match=f"cluster-1.safetensors.*{why}"):
            restore_optimizer(torch.optim.Adam(ctl.parameters()), tensors, saved)


@pytest.mark.parametrize("kind", ["controller", "classifier"])
def test_a_model_file_from_before_object_sets_loads_with_the_same_outputs(tmp_path, kind):
    from stlsynth.models import DeepSetsClassifier, RNNController

    torch.manual_seed(0)
    if kind == "controller":
        model = RNNController(5, 2, (-2.0, -10.0), (2.0, 10.0), hidden=6, heading_dim=2)
    else:
        model = DeepSetsClassifier(5, 3, hidden_a=(6,), hidden_b=(4,))
    # Written as stlsynth wrote it before: one encoder, no set number, no "environment".
    old_arch = {k: v for k, v in model.architecture().items() if k != "environment"}
    old_state = {
        k.replace("norm_p.0.", "norm_p.").replace("phi.0.", "phi.").replace("nn_a.0.", "nn_a."): v
        for k, v in model.state_dict().items()
    }
    model.architecture = lambda: old_arch
    model.state_dict = lambda: old_state
    path = tmp_path / "old.safetensors"
    save_module(path, model, META)
    loaded, _, _ = load_module(path)
    x0, params = torch.randn(4, 5), torch.rand(4, 3, 3) * 5
    del model.state_dict, model.architecture
    if kind == "controller":
        state = model.initial_state(x0, params)
        torch.testing.assert_close(
            loaded.step(x0, params, state)[0], model.step(x0, params, state)[0]
        )
    else:
        torch.testing.assert_close(loaded(x0, params), model(x0, params))

"""The shard store: resumption, refusal to mix configurations, refusal of shards and
manifests that are not what was written."""

from __future__ import annotations

import hashlib
import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stlsynth.errors import ConfigError, StlsynthError
from stlsynth.shards import ShardStore


def _arrays(n=4, offset=0):
    """A shard's arrays: item numbers ``offset ..`` and random values."""
    rng = np.random.default_rng(offset)
    return {"index": np.arange(offset, offset + n), "x": rng.normal(size=(n, 3))}


def test_shard_store_resumes_and_refuses_another_config(tmp_path):
    store = ShardStore(tmp_path / "s", "abc", n_items=10, shard_size=4)
    assert store.n_shards == 3 and list(store.shard_items(2)) == [8, 9]
    store.write(1, _arrays(4, 4))
    again = ShardStore(tmp_path / "s", "abc", n_items=10, shard_size=4)
    assert again.pending() == [0, 2] and again.read(1)["index"].tolist() == [4, 5, 6, 7]
    with pytest.raises(ConfigError, match="another configuration"):
        ShardStore(tmp_path / "s", "xyz", n_items=10, shard_size=4)


@pytest.mark.parametrize(
    ("n_items", "shard_size", "error", "message"),
    [
        (0, 4, ValueError, "n_items must be > 0, got 0"),
        (10, -1, ValueError, "shard_size must be > 0, got -1"),
        (2.5, 4, TypeError, "n_items must be an integer, got 2.5"),
        (10, True, TypeError, "shard_size must be an integer, got True"),
    ],
)
def test_shard_store_misuse_raises_type_or_value_error_not_config_error(
    tmp_path, n_items, shard_size, error, message
):
    with pytest.raises(error) as err:
        ShardStore(tmp_path / "t", "abc", n_items=n_items, shard_size=shard_size)
    assert str(err.value) == message and not isinstance(err.value, ConfigError)
    assert not (tmp_path / "t").exists()


def _filled_store(folder, n=20, shard_size=5):
    store = ShardStore(folder, "abc", n_items=n, shard_size=shard_size)
    for s in range(store.n_shards):
        items = store.shard_items(s)
        store.write(s, _arrays(len(items), items.start))
    return store


def _manifest(folder):
    return json.loads((folder / "manifest.json").read_text())


def test_manifest_records_each_shards_sha256_and_items(tmp_path):
    _filled_store(tmp_path, n=12, shard_size=5)
    shards = _manifest(tmp_path)["shards"]
    assert sorted(shards) == ["0", "1", "2"]
    for key, entry in shards.items():
        data = (tmp_path / f"shard-{int(key):05d}.npz").read_bytes()
        assert entry["sha256"] == hashlib.sha256(data).hexdigest()
    assert [shards[k]["index"] for k in "012"] == [[0, 1, 2, 3, 4], [5, 6, 7, 8, 9], [10, 11]]


def test_shard_store_refuses_a_shard_copied_over_another(tmp_path):
    _filled_store(tmp_path)
    shutil.copyfile(tmp_path / "shard-00002.npz", tmp_path / "shard-00003.npz")
    store = ShardStore(tmp_path, "abc", n_items=20, shard_size=5)
    assert store.read(2)["index"].tolist() == list(range(10, 15))
    with pytest.raises(StlsynthError, match=r"shard-00003\.npz does not match the SHA-256"):
        store.read(3)
    # Deleting the refused file recovers: the shard is pending again.
    (tmp_path / "shard-00003.npz").unlink()
    assert ShardStore(tmp_path, "abc", n_items=20, shard_size=5).pending() == [3]


def test_shard_store_refuses_a_manifest_entry_that_points_at_another_shard(tmp_path):
    _filled_store(tmp_path)
    manifest = _manifest(tmp_path)
    manifest["shards"]["3"] = manifest["shards"]["2"]  # shard 3 "is" shard 2's file
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(StlsynthError, match=r"manifest\.json is not a shard manifest.*'3'"):
        ShardStore(tmp_path, "abc", n_items=20, shard_size=5)


def test_shard_store_refuses_a_shard_whose_items_differ_from_the_manifest(tmp_path):
    # Shard 2's content under shard 3's name, with the manifest's hash rewritten to match:
    # the instance numbers inside the file still give it away.
    _filled_store(tmp_path)
    shutil.copyfile(tmp_path / "shard-00002.npz", tmp_path / "shard-00003.npz")
    manifest = _manifest(tmp_path)
    manifest["shards"]["3"]["sha256"] = manifest["shards"]["2"]["sha256"]
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    store = ShardStore(tmp_path, "abc", n_items=20, shard_size=5)
    with pytest.raises(StlsynthError, match=r"shard-00003\.npz holds items 10-14, not .* 15-19"):
        store.read(3)


@settings(max_examples=60, deadline=None)
@given(
    cut=st.integers(0, 10_000),
    offset=st.integers(0, 10_000),
    junk=st.binary(min_size=1, max_size=64),
)
def test_shard_store_refuses_truncated_or_scribbled_shards(cut, offset, junk):
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        _filled_store(folder, n=10)
        path = folder / "shard-00001.npz"
        data = path.read_bytes()
        damaged = data[: cut % len(data)]
        scribbled = bytearray(data)
        at = offset % len(data)
        scribbled[at : at + len(junk)] = junk
        store = ShardStore(folder, "abc", n_items=10, shard_size=5)
        for content in (damaged, bytes(scribbled)):
            if content == data:
                continue
            path.write_bytes(content)
            with pytest.raises(StlsynthError, match=r"shard-00001\.npz") as err:
                store.read(1)
            assert "\n" not in str(err.value)


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        (bytes(range(256)), "not valid JSON"),
        (b"\xef\xbb\xbf{", "not valid JSON"),
        (b"[1, 2]", "a JSON list, not an object"),
        (b'"shards"', "a JSON str"),
        (b'{"config_hash": 5, "shard_size": 5}', "config_hash is not a string"),
        (b'{"config_hash": "abc", "shard_size": "5"}', "shard_size is not a positive"),
        (b'{"config_hash": "abc", "shard_size": 5, "shards": []}', "shards is not an object"),
        (b'{"config_hash": "abc", "shard_size": 5, "shards": {"x": 1}}', "not a shard number"),
        (b'{"config_hash": "abc", "shard_size": 5, "shards": {"0": 7}}', "not an object"),
        (
            b'{"config_hash": "abc", "shard_size": 5, "shards": {"0": {"file": '
            b'"../../etc/passwd"}}}',
            "file is not shard-00000.npz",
        ),
        (
            b'{"config_hash": "abc", "shard_size": 5, "shards": {"0": {"file": '
            b'"shard-00000.npz", "sha256": "00", "index": [0]}}}',
            "sha256 is not 64",
        ),
        (
            b'{"config_hash": "abc", "shard_size": 5, "shards": {"0": {"file": '
            b'"shard-00000.npz", "sha256": "' + b"0" * 64 + b'", "index": ["0"]}}}',
            "index is not a run",
        ),
    ],
)
def test_shard_store_refuses_a_damaged_manifest_naming_it(tmp_path, content, problem):
    (tmp_path / "manifest.json").write_bytes(content)
    with pytest.raises(StlsynthError) as err:
        ShardStore(tmp_path, "abc", n_items=10, shard_size=5)
    message = str(err.value)
    assert "manifest.json is not a shard manifest" in message and problem in message
    assert "\n" not in message and "delete the file" in message


def test_shard_store_refuses_a_folder_in_place_of_its_manifest_before_any_work(tmp_path):
    (tmp_path / "manifest.json").mkdir()
    with pytest.raises(StlsynthError, match=r"manifest.json is not a file") as err:
        ShardStore(tmp_path, "abc", n_items=10, shard_size=5)
    assert "\n" not in str(err.value)
    assert [p.name for p in tmp_path.iterdir()] == ["manifest.json"]


def test_another_configuration_message_names_no_command_line_flag(tmp_path):
    ShardStore(tmp_path, "abc", n_items=10, shard_size=5)
    with pytest.raises(ConfigError) as err:
        ShardStore(tmp_path, "xyz", n_items=10, shard_size=5)
    assert "--" not in str(err.value) and "recompute the stage" in str(err.value)


def test_shard_store_refuses_an_older_manifest_of_file_names_only(tmp_path):
    _filled_store(tmp_path, n=10)
    old = {"config_hash": "abc", "n_items": 10, "shard_size": 5}
    old["shards"] = {"0": "shard-00000.npz", "1": "shard-00001.npz"}
    (tmp_path / "manifest.json").write_text(json.dumps(old))
    with pytest.raises(StlsynthError) as err:
        ShardStore(tmp_path, "abc", n_items=10, shard_size=5)
    message = str(err.value)
    assert "manifest.json is not a shard manifest (shard '0': not an object)" in message
    assert "\n" not in message and "delete the file" in message


def test_shard_store_recomputes_a_last_shard_written_for_fewer_items(tmp_path):
    store = ShardStore(tmp_path, "abc", n_items=10, shard_size=4)
    store.write(2, _arrays(2, 8))  # items 8 and 9
    assert ShardStore(tmp_path, "abc", n_items=10, shard_size=4).pending() == [0, 1]
    # With n = 12, shard 2 must hold 8-11: the stored one is short and recomputed.
    assert ShardStore(tmp_path, "abc", n_items=12, shard_size=4).pending() == [0, 1, 2]


def test_shard_store_write_refuses_the_items_of_another_shard(tmp_path):
    store = ShardStore(tmp_path, "abc", n_items=10, shard_size=4)
    with pytest.raises(StlsynthError, match="shard 1 must hold items 4-7, got 0-3"):
        store.write(1, _arrays(4, 0))
    assert store.pending() == [0, 1, 2] and not (tmp_path / "shard-00001.npz").exists()

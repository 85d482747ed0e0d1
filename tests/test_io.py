"""Atomic writes (no partial file, the umask honoured, a folder in the way named) and npz
archives read without pickle."""

from __future__ import annotations

import contextlib
import io
import os
import stat

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stlsynth.errors import StlsynthError
from stlsynth.io import atomic_write_text, load_npz_bytes, save_npz


def test_atomic_write_leaves_no_partial_file(tmp_path, monkeypatch):
    path = tmp_path / "f.txt"
    atomic_write_text(path, "old")

    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr("os.replace", boom)
    with pytest.raises(OSError):
        atomic_write_text(path, "new")
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["f.txt"]


@contextlib.contextmanager
def _umask(mask):
    old = os.umask(mask)
    try:
        yield
    finally:
        os.umask(old)


@pytest.mark.parametrize(("mask", "mode"), [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_atomic_write_honours_the_umask(tmp_path, mask, mode):
    with _umask(mask):
        atomic_write_text(tmp_path / "f.txt", "text")
        save_npz(tmp_path / "a.npz", {"x": np.arange(3)})
    assert stat.S_IMODE((tmp_path / "f.txt").stat().st_mode) == mode
    assert stat.S_IMODE((tmp_path / "a.npz").stat().st_mode) == mode


def test_atomic_write_refuses_a_folder_in_its_place_naming_it(tmp_path):
    (tmp_path / "a.json" / "inner").mkdir(parents=True)
    with pytest.raises(StlsynthError, match=r"a.json is not a file but must become one"):
        atomic_write_text(tmp_path / "a.json", "{}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


def _npz(arrays):
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_load_npz_bytes_gives_arrays_or_one_line_naming_the_source(data):
    good = _npz({"a": np.arange(6.0).reshape(2, 3), "s": np.array(["x", "yz"])})
    kind = data.draw(st.sampled_from(["truncate", "scribble", "random"]))
    if kind == "truncate":
        content = good[: data.draw(st.integers(0, len(good) - 1))]
    elif kind == "scribble":
        at = data.draw(st.integers(0, len(good) - 1))
        junk = data.draw(st.binary(min_size=1, max_size=32))
        content = good[:at] + junk + good[at + len(junk) :]
    else:
        content = data.draw(st.binary(max_size=600))
    try:
        arrays = load_npz_bytes(content, "some/file.npz")
    except StlsynthError as err:
        assert str(err).startswith("some/file.npz is not a readable .npz archive")
        assert "\n" not in str(err)
    else:
        assert isinstance(arrays, dict)
        assert all(isinstance(v, np.ndarray) for v in arrays.values())


def test_load_npz_bytes_refuses_a_single_array_and_pickled_objects():
    buf = io.BytesIO()
    np.save(buf, np.arange(3))
    with pytest.raises(StlsynthError, match="single array"):
        load_npz_bytes(buf.getvalue(), "x.npz")
    with pytest.raises(StlsynthError, match=r"x\.npz is not a readable \.npz archive: Object"):
        load_npz_bytes(_npz({"o": np.array([{"a": 1}], dtype=object)}), "x.npz")

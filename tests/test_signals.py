"""Reading signal files: what a valid file holds, and a clean SignalError for anything else."""

from __future__ import annotations

import io
import json
import math
import struct
import tracemalloc
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from numpy.lib import format as npy_format

from stlsynth.cli import main
from stlsynth.errors import SignalError
from stlsynth.signals import load_signal


def _write(tmp_path: Path, name: str, content: bytes | str) -> Path:
    path = tmp_path / name
    if isinstance(content, str):
        content = content.encode()
    path.write_bytes(content)
    return path


def _npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=False)
    return buffer.getvalue()


def _npy_with_header(header: str, data: bytes = b"", version: int = 1) -> bytes:
    """A .npy file written by hand: magic, version, header length, header text, data."""
    text = header.encode("latin1")
    length = struct.pack("<H", len(text)) if version == 1 else struct.pack("<I", len(text))
    return b"\x93NUMPY" + bytes([version, 0]) + length + text + data


# --------------------------------------------------------------------------- CSV


def test_csv_header_of_names_is_skipped_and_values_are_read(tmp_path):
    path = _write(tmp_path, "s.csv", "p1,p2\n0,0\n1,2\n3,1\n")
    np.testing.assert_array_equal(load_signal(path), [[[0.0, 0.0], [1.0, 2.0], [3.0, 1.0]]])


def test_csv_reads_header_spaces_crlf_blank_lines_and_comments(tmp_path):
    path = _write(
        tmp_path, "s.csv", "\r\n# a comment\r\n p1 , p2 \r\n0, 1.5\r\n# between\r\n-2e1,+3\r\n\n"
    )
    np.testing.assert_array_equal(load_signal(path), [[[0.0, 1.5], [-20.0, 3.0]]])


def test_csv_comment_lines_count_in_the_line_numbers_and_the_help_says_so(tmp_path, capsys):
    path = _write(tmp_path, "s.csv", "x,y\n1,2\n\t# a comment\n3,x\n")
    with pytest.raises(SignalError, match=r"line 4, column 2: 'x' is not a number"):
        load_signal(path)
    with pytest.raises(SystemExit):
        main(["check-spec", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert "CSV lines starting with # are comments, skipped" in help_text


def test_csv_first_row_after_a_bom_is_data_not_header(tmp_path):
    path = _write(tmp_path, "b.csv", b"\xef\xbb\xbf-1,0\n5,0\n5,0\n")
    np.testing.assert_array_equal(load_signal(path), [[[-1.0, 0.0], [5.0, 0.0], [5.0, 0.0]]])


def test_csv_header_after_a_bom_is_skipped(tmp_path):
    path = _write(tmp_path, "b.csv", b"\xef\xbb\xbfx,y\n1,2\n")
    np.testing.assert_array_equal(load_signal(path), [[[1.0, 2.0]]])


@pytest.mark.parametrize(
    ("content", "where", "what"),
    [
        ("-1,0,\n5,0,\n", "line 1, column 3", "empty cell"),
        ("-1,\n5,0\n", "line 1, column 2", "empty cell"),
        (",0\n5,0\n", "line 1, column 1", "empty cell"),
        ("x,y\n1,2\n3, \n", "line 3, column 2", "empty cell"),
        ("-1,\x000\n5,0\n", "line 1, column 2", "NUL byte"),
        ("x,y\n1,2\n\x00,3\n", "line 3, column 1", "NUL byte"),
        ("t,1\n5,0\n", "line 1, column 1", "'t' is not a number"),
        ("1,2\n3,abc\n", "line 2, column 2", "'abc' is not a number"),
        ("x,y\nx,y\n", "line 2, column 1", "'x' is not a number"),
        ("1,2\n3,1 # note\n", "line 2, column 2", "is not a number"),
    ],
)
def test_csv_bad_cell_in_a_data_row_is_refused_with_line_and_column(tmp_path, content, where, what):
    path = _write(tmp_path, "s.csv", content)
    with pytest.raises(SignalError, match=r"s\.csv") as info:
        load_signal(path)
    assert where in str(info.value) and what in str(info.value)


@pytest.mark.parametrize("cell", ["1_000", "0x10", "\u0661", "\uff11", "1e", ".", "--1", "1.2.3"])
def test_csv_refuses_number_spellings_beyond_plain_decimals(tmp_path, cell):
    path = _write(tmp_path, "s.csv", f"0\n{cell}\n")
    with pytest.raises(SignalError, match=r"line 2, column 1: .* is not a number"):
        load_signal(path)


@pytest.mark.parametrize("cell", ["nan", "NaN", "inf", "-Infinity", "1e999", "-1e400"])
def test_csv_refuses_non_finite_values_with_their_position(tmp_path, cell):
    path = _write(tmp_path, "s.csv", f"a,b\n0,1\n2,{cell}\n")
    with pytest.raises(SignalError, match=r"line 3, column 2: .* is not a finite number"):
        load_signal(path)


@pytest.mark.parametrize("content", ["1\n\n2\n", "x\n\n1\n2\n", "1,2\n \t\n3,4\n"])
def test_csv_blank_line_between_rows_is_refused_not_skipped(tmp_path, content):
    path = _write(tmp_path, "s.csv", content)
    with pytest.raises(SignalError, match="line 2 is blank, between rows"):
        load_signal(path)


def test_csv_blank_lines_before_and_after_the_rows_are_skipped(tmp_path):
    path = _write(tmp_path, "s.csv", "\n \n1\n2\n\n\t\n")
    np.testing.assert_array_equal(load_signal(path), [[[1.0], [2.0]]])


def test_csv_refuses_rows_of_different_widths(tmp_path):
    path = _write(tmp_path, "s.csv", "x,y\n1,2\n3,4,5\n")
    with pytest.raises(SignalError, match="line 3 has 3 columns but line 1 has 2"):
        load_signal(path)


def test_csv_refuses_text_that_is_not_utf8_naming_the_line(tmp_path):
    path = _write(tmp_path, "s.csv", b"x,y\n1,2\n3,\xff\n")
    with pytest.raises(SignalError, match=r"line 3: not UTF-8 text \(byte 0xff\)"):
        load_signal(path)


@pytest.mark.parametrize("content", ["", "\n\n", "x,y\n", "# only a comment\n", "\ufeff"])
def test_csv_without_data_rows_is_refused(tmp_path, content):
    path = _write(tmp_path, "s.csv", content)
    with pytest.raises(SignalError, match="holds no data rows"):
        load_signal(path)


# --------------------------------------------------------------------------- .npy


@pytest.mark.parametrize("dtype", ["<f8", ">f8", "<f4", "<f2", "<i8", ">i4", "|u1", "<u8"])
@pytest.mark.parametrize("fortran", [False, True])
def test_npy_of_every_real_dtype_and_order_reads_its_values(tmp_path, dtype, fortran):
    values = np.arange(24).reshape(2, 4, 3)
    array = values.astype(dtype)
    array = np.asfortranarray(array) if fortran else array
    path = _write(tmp_path, "s.npy", _npy_bytes(array))
    got = load_signal(path)
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got, values)


def test_npy_of_one_signal_gets_a_batch_axis(tmp_path):
    path = _write(tmp_path, "s.npy", _npy_bytes(np.array([[1.0, 2.0], [3.0, 4.0]])))
    np.testing.assert_array_equal(load_signal(path), [[[1.0, 2.0], [3.0, 4.0]]])


def test_npz_renamed_npy_is_refused(tmp_path):
    buffer = io.BytesIO()
    np.savez(buffer, x=np.zeros((3, 2)))
    path = _write(tmp_path, "s.npy", buffer.getvalue())
    with pytest.raises(SignalError, match="is a zip archive"):
        load_signal(path)


def test_empty_npy_is_refused(tmp_path):
    with pytest.raises(SignalError, match=r"'.*s\.npy' is empty"):
        load_signal(_write(tmp_path, "s.npy", b""))


@pytest.mark.parametrize("content", [b"1,2\n3,4\n", b"\x93NUMPY", b"\x93NUMP"])
def test_npy_without_the_magic_string_is_refused(tmp_path, content):
    with pytest.raises(SignalError, match=r"is not a \.npy file"):
        load_signal(_write(tmp_path, "s.npy", content))


def test_npy_header_declaring_more_data_than_the_file_holds_is_refused_without_allocating(
    tmp_path,
):
    header = "{'descr': '<f8', 'fortran_order': False, 'shape': (1000000000000, 2), }"
    path = _write(tmp_path, "s.npy", _npy_with_header(header, b"\0" * 64))
    tracemalloc.start()
    try:
        with pytest.raises(SignalError, match=r"declares shape \(1000000000000, 2\)"):
            load_signal(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20


@pytest.mark.parametrize("change", ["truncate", "append"])
def test_npy_with_data_missing_or_extra_bytes_is_refused(tmp_path, change):
    raw = _npy_bytes(np.zeros((4, 2)))
    raw = raw[:-3] if change == "truncate" else raw + b"\0"
    with pytest.raises(SignalError, match="bytes follow the header"):
        load_signal(_write(tmp_path, "s.npy", raw))


def test_complex_npy_is_refused_not_cut_to_its_real_part(tmp_path):
    path = _write(tmp_path, "s.npy", _npy_bytes(np.ones((3, 2)) + 1j))
    with pytest.raises(SignalError, match="complex"):
        load_signal(path)


class _Unpickled:
    """An object that records it was unpickled."""

    seen: bool = False

    def __init__(self) -> None:
        self.state = 1

    def __setstate__(self, state: dict) -> None:
        type(self).seen = True


def test_object_npy_is_refused_without_unpickling(tmp_path):
    array = np.empty((2, 2), dtype=object)
    array[:] = [[_Unpickled(), 1], [2, 3]]
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=True)
    np.load(io.BytesIO(buffer.getvalue()), allow_pickle=True)  # the canary works
    assert _Unpickled.seen
    _Unpickled.seen = False
    with pytest.raises(SignalError, match="Python objects"):
        load_signal(_write(tmp_path, "s.npy", buffer.getvalue()))
    assert not _Unpickled.seen


@pytest.mark.parametrize(
    ("array", "match"),
    [
        (np.zeros((3, 2), dtype=[("a", "<f8"), ("b", "<f8")]), "structured"),
        (np.zeros((3, 2), dtype=bool), "does not hold numbers"),
        (np.array([["a", "b"], ["c", "d"]]), "does not hold numbers"),
        (np.zeros((3, 2), dtype="datetime64[s]"), "does not hold numbers"),
    ],
)
def test_npy_of_a_dtype_that_is_not_real_numbers_is_refused(tmp_path, array, match):
    with pytest.raises(SignalError, match=match):
        load_signal(_write(tmp_path, "s.npy", _npy_bytes(array)))


@pytest.mark.parametrize(
    "header",
    [
        "{'descr': '<f8', 'fortran_order': False, 'shape': (2, -1), }",
        "{'descr': '<f8', 'fortran_order': False, 'shape': (True, 1), }",
        "{'descr': 'xyz', 'fortran_order': False, 'shape': (2, 1), }",
        "{'descr': '<f8', 'fortran_order': 1, 'shape': (2, 1), }",
        "{'descr': '<f8', 'shape': (2, 1), }",
        "[1, 2, 3]",
        "- " * 4000 + "1",
        "{'descr': '<f8', 'fortran_order': False, 'shape': (2," + "9" * 5000 + ")}",
        "{'descr': '<f8', 'fortran_order': False, 'shape': \x000,), }",
    ],
)
def test_npy_with_a_corrupt_header_is_refused(tmp_path, header):
    path = _write(tmp_path, "s.npy", _npy_with_header(header, b"\0" * 16))
    with pytest.raises(SignalError, match=r"corrupt \.npy header"):
        load_signal(path)


def test_npy_format_version_3_is_refused(tmp_path):
    header = "{'descr': '<f8', 'fortran_order': False, 'shape': (1, 1), }"
    path = _write(tmp_path, "s.npy", _npy_with_header(header, b"\0" * 8, version=3))
    with pytest.raises(SignalError, match=r"format version 3\.0"):
        load_signal(path)


@pytest.mark.parametrize("shape", [(6,), (1, 2, 3, 1)])
def test_npy_of_rank_other_than_2_or_3_is_refused(tmp_path, shape):
    path = _write(tmp_path, "s.npy", _npy_bytes(np.zeros(shape)))
    with pytest.raises(SignalError, match=r"expected \(T\+1, n\) or \(B, T\+1, n\)"):
        load_signal(path)


@pytest.mark.parametrize("shape", [(0, 2), (2, 0), (1, 0, 2)])
def test_npy_with_an_empty_axis_is_refused(tmp_path, shape):
    path = _write(tmp_path, "s.npy", _npy_bytes(np.zeros(shape)))
    with pytest.raises(SignalError, match="holds no values"):
        load_signal(path)


def test_npy_with_an_empty_axis_and_a_huge_one_is_refused(tmp_path):
    header = "{'descr': '<f8', 'fortran_order': False, 'shape': (0, 105, 11100112022255588), }"
    path = _write(tmp_path, "s.npy", _npy_with_header(header))
    with pytest.raises(SignalError, match="holds no values"):
        load_signal(path)


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_npy_non_finite_value_is_refused_with_its_position(tmp_path, value):
    array = np.zeros((2, 4, 3))
    array[1, 2, 0] = value
    path = _write(tmp_path, "s.npy", _npy_bytes(array))
    with pytest.raises(SignalError, match="at signal 1, step 2, component 0"):
        load_signal(path)


def test_npy_value_beyond_float64_is_refused_as_non_finite(tmp_path):
    array = np.array([[1.0], [np.finfo(np.longdouble).max]], dtype=np.longdouble)
    if np.finfo(np.longdouble).max <= np.finfo(np.float64).max:
        pytest.skip("long double is float64 here")
    path = _write(tmp_path, "s.npy", _npy_bytes(array))
    with pytest.raises(SignalError, match=r"not a finite float64.*at step 1, component 0"):
        load_signal(path)


# --------------------------------------------------------------------------- paths


def test_missing_file_is_refused(tmp_path):
    with pytest.raises(SignalError, match="does not exist"):
        load_signal(tmp_path / "none.npy")


def test_directory_is_refused(tmp_path):
    (tmp_path / "d.npy").mkdir()
    with pytest.raises(SignalError, match="is a directory"):
        load_signal(tmp_path / "d.npy")


def test_wrong_suffix_is_refused(tmp_path):
    with pytest.raises(SignalError, match=r"must end in .npy or .csv"):
        load_signal(_write(tmp_path, "s.txt", "1,2\n"))


def test_unreadable_file_is_refused(tmp_path, monkeypatch):
    path = _write(tmp_path, "s.csv", "1,2\n")
    original = Path.open

    def refuse(self, *args, **kwargs):
        if self == path:
            raise PermissionError(13, "Permission denied", str(self))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(Path, "open", refuse)
    with pytest.raises(SignalError, match="cannot be read: Permission denied"):
        load_signal(path)


# --------------------------------------------------------------------------- fuzz

_finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
_names = st.from_regex(r"[A-Za-z_][A-Za-z0-9_\[\]]{0,5}", fullmatch=True).filter(
    lambda s: s.lower() not in ("nan", "inf", "infinity")
)
# Cells no data row may hold, each with whether it is a name (which a header row may hold).
_BAD_CELLS = {
    "": False,
    " ": False,
    "\x00": False,
    "1\x002": False,
    "nan": False,
    "-inf": False,
    "1e999": False,
    "1_0": True,
    "\u0661": True,
    "abc": True,
    "0x1f": True,
}


@dataclass
class CsvCase:
    """A CSV file's bytes, the values written in it, and where its one bad cell is, if any."""

    text: bytes
    values: np.ndarray
    bad: tuple[int, int] | None  # (line, column), 1-based


@st.composite
def csv_cases(draw: st.DrawFn) -> CsvCase:
    """A CSV of values drawn here, in one of many spellings, with at most one bad cell."""
    shape = hnp.array_shapes(min_dims=2, max_dims=2, max_side=6)
    values = draw(hnp.arrays(np.float64, shape, elements=_finite))
    rows, cols = values.shape
    spell = draw(st.sampled_from([repr, "{:.17e}".format, "{:+.17g}".format]))
    pad = draw(st.sampled_from(["", " ", "\t"]))
    eol = draw(st.sampled_from(["\n", "\r\n"]))
    header = draw(st.booleans())
    lead = draw(st.sampled_from(["", "# a comment" + eol, eol]))
    table = [[pad + spell(float(v)) + pad for v in row] for row in values]
    bad = None
    if draw(st.booleans()):
        row, col = draw(st.integers(0, rows - 1)), draw(st.integers(0, cols))
        blank = cols == 1  # a blank cell would make a blank line: another rule, tested apart
        cells = sorted(c for c in _BAD_CELLS if c.strip() or not blank)
        cell = "" if col == cols else draw(st.sampled_from(cells))
        becomes_header = row == 0 and not header and cols == 1 and _BAD_CELLS[cell]
        if not becomes_header:
            table[row][col : col + 1] = [cell]  # col == cols: a trailing comma
            bad = (row + 1 + int(header) + int(bool(lead)), col + 1)
    lines = [",".join(r) for r in table]
    if header:
        lines.insert(0, ",".join(draw(st.lists(_names, min_size=cols, max_size=cols))))
    text = lead + eol.join(lines) + draw(st.sampled_from(["", eol, eol + eol]))
    bom = b"\xef\xbb\xbf" if draw(st.booleans()) else b""
    return CsvCase(bom + text.encode(), values, bad)


_REAL_DTYPES = ["<f8", ">f8", "<f4", "<f2", "<i4", ">i8", "|u1", "|i1"]
_OTHER_DTYPES = ["<c16", "|b1", "<U2", "|S3", "<M8[s]", "|O", "|V8"]


@st.composite
def npy_files(draw: st.DrawFn) -> bytes:
    """A .npy of an array drawn here, as saved or truncated, padded or with one byte changed."""
    dtype = np.dtype(draw(st.sampled_from(_REAL_DTYPES)))
    shape = draw(hnp.array_shapes(min_dims=1, max_dims=4, min_side=0, max_side=5))
    size = dtype.itemsize * math.prod(shape)
    data = draw(st.binary(min_size=size, max_size=size))
    raw = _npy_bytes(np.frombuffer(data, dtype=dtype).reshape(shape))
    change = draw(st.sampled_from(["none", "truncate", "append", "byte"]))
    if change == "truncate":
        raw = raw[: draw(st.integers(0, len(raw) - 1))]
    elif change == "append":
        raw += draw(st.binary(min_size=1, max_size=64))
    elif change == "byte":
        at = draw(st.integers(0, len(raw) - 1))
        raw = raw[:at] + bytes([draw(st.integers(0, 255))]) + raw[at + 1 :]
    return raw


@st.composite
def npy_headers(draw: st.DrawFn) -> bytes:
    """A hand-written .npy header of any dtype, order and shape, followed by any bytes."""
    descr = draw(st.sampled_from(_REAL_DTYPES + _OTHER_DTYPES))
    shape = tuple(draw(st.lists(st.integers(-2, 10**13) | st.integers(0, 4), max_size=4)))
    order = draw(st.sampled_from(["False", "True", "1", "None"]))
    header = f"{{'descr': '{descr}', 'fortran_order': {order}, 'shape': {shape}, }}"
    data = draw(st.binary(max_size=256))
    return _npy_with_header(header, data, version=draw(st.sampled_from([1, 2])))


_NPY_READERS = {(1, 0): npy_format.read_array_header_1_0, (2, 0): npy_format.read_array_header_2_0}


def _npy_reference(raw: bytes) -> np.ndarray | None:
    """What a .npy file's bytes hold as a batch of signals, read by numpy; None if invalid.

    Valid: a version 1.0 or 2.0 header of a real integer or float dtype and a shape of rank
    2 or 3 without an empty axis, exactly the data bytes that shape needs, finite values.
    """
    fp = io.BytesIO(raw)
    try:
        version = npy_format.read_magic(fp)
        if version not in _NPY_READERS:
            return None
        shape, _, dtype = _NPY_READERS[version](fp)
    except Exception:  # anything numpy cannot read is invalid
        return None
    if dtype.kind not in "iuf" or dtype.names or len(shape) not in (2, 3) or 0 in shape:
        return None
    if len(raw) - fp.tell() != math.prod(shape) * dtype.itemsize:
        return None
    with np.errstate(over="ignore", invalid="ignore"):
        values = np.load(io.BytesIO(raw), allow_pickle=False).astype(np.float64)
    if not np.isfinite(values).all():
        return None
    return values[None] if values.ndim == 2 else values


def _strict_json(text: str) -> list[dict]:
    def refuse(name: str) -> None:
        raise AssertionError(f"{name} is not JSON")

    return [json.loads(line, parse_constant=refuse) for line in text.splitlines()]


def _cli(capsys: pytest.CaptureFixture, formula: str, path: Path) -> tuple[list[dict], str]:
    """check-spec --json on ``path``: its JSON rows, or [] and its one error line."""
    status = main(["check-spec", formula, "--signal", str(path), "--json"])
    out, err = capsys.readouterr()
    if status == 0:
        assert err == ""
        return _strict_json(out), ""
    assert status == 2 and out == ""
    assert err.startswith("stlsynth: error: ") and err.count("\n") == 1, err
    return [], err


def _check_csv(tmp_path: Path, capsys: pytest.CaptureFixture, case: CsvCase) -> None:
    path = _write(tmp_path, "s.csv", case.text)
    if case.bad is None:
        np.testing.assert_array_equal(load_signal(path), case.values[None])
    else:
        with pytest.raises(SignalError, match="line {}, column {}:".format(*case.bad)):
            load_signal(path)


def _check_csv_cli(tmp_path: Path, capsys: pytest.CaptureFixture, case: CsvCase) -> None:
    rows, err = _cli(capsys, "G x[0] > 0", _write(tmp_path, "s.csv", case.text))
    if case.bad is None:
        lowest = float(case.values[:, 0].min())
        assert rows == [{"signal": 0, "robustness": lowest, "satisfied": lowest > 0}]
    else:
        assert "s.csv" in err and "line {}, column {}:".format(*case.bad) in err


def _check_npy(tmp_path: Path, capsys: pytest.CaptureFixture, raw: bytes) -> None:
    path = _write(tmp_path, "s.npy", raw)
    expected = _npy_reference(raw)
    if expected is None:
        with pytest.raises(SignalError, match=r"s\.npy"):
            load_signal(path)
    else:
        np.testing.assert_array_equal(load_signal(path), expected)


def _check_npy_cli(tmp_path: Path, capsys: pytest.CaptureFixture, raw: bytes) -> None:
    rows, err = _cli(capsys, "x[0] > 0", _write(tmp_path, "s.npy", raw))
    expected = _npy_reference(raw)
    if expected is None:
        assert "s.npy" in err
    else:
        first = expected[:, 0, 0].tolist()
        assert rows == [
            {"signal": i, "robustness": v, "satisfied": v > 0} for i, v in enumerate(first)
        ]


def _check_csv_bytes(tmp_path: Path, capsys: pytest.CaptureFixture, raw: bytes) -> None:
    """Random bytes as a CSV: finite float64 signals, or a SignalError naming the file."""
    path = _write(tmp_path, "s.csv", raw)
    try:
        signal = load_signal(path)
    except SignalError as exc:
        assert "s.csv" in str(exc)
        signal = None
    rows, err = _cli(capsys, "x[0] > 0", path)
    if signal is None:
        assert "s.csv" in err
    else:
        assert signal.dtype == np.float64 and signal.shape[0] == 1 and np.isfinite(signal).all()
        assert [r["robustness"] for r in rows] == [float(signal[0, 0, 0])]


_csv_bytes = st.binary(max_size=200) | st.lists(
    st.sampled_from(["1", "-2.5", "e", ",", "\n", " ", "\x00", "\xff", "nan", "x", "\r", "#"]),
    max_size=30,
).map(lambda parts: "".join(parts).encode("utf-8", "surrogateescape"))
_npy_bytes_any = npy_files() | npy_headers() | st.binary(max_size=200)

_FUZZ_CHECKS = {
    "csv": (csv_cases(), _check_csv),
    "csv through check-spec": (csv_cases(), _check_csv_cli),
    "npy": (_npy_bytes_any, _check_npy),
    "npy through check-spec": (_npy_bytes_any, _check_npy_cli),
    "random csv bytes, both ways": (_csv_bytes, _check_csv_bytes),
}


def _fuzz(name: str, tmp_path: Path, capsys: pytest.CaptureFixture, examples: int) -> None:
    strategy, check = _FUZZ_CHECKS[name]

    @settings(max_examples=examples, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(case=strategy)
    def run(case):
        check(tmp_path, capsys, case)

    run()


@pytest.mark.parametrize("name", sorted(_FUZZ_CHECKS))
def test_fuzz_signal_file_gives_the_values_written_or_one_clean_error(name, tmp_path, capsys):
    _fuzz(name, tmp_path, capsys, examples=60)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(_FUZZ_CHECKS))
def test_fuzz_signal_file_long_run(name, tmp_path, capsys):
    _fuzz(name, tmp_path, capsys, examples=3000)


@pytest.mark.parametrize("first", ["\u22121", "\uff11", "-1_0", "- 1", "1\u00a0"])
def test_csv_first_cell_of_a_non_ascii_or_malformed_number_is_refused_not_a_header(tmp_path, first):
    path = _write(tmp_path, "m.csv", f"{first}\n5\n5\n")
    with pytest.raises(SignalError, match=r"line 1, column 1: .* is not a number"):
        load_signal(path)

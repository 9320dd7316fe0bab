"""Star lists (CSV x,y,flux): good files load brightest first; bad ones are one-line InputErrors."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dzc.io.errors import InputError
from dzc.io.starlist import read_star_csv


def _write(tmp_path, content, name="stars.csv"):
    path = tmp_path / name
    if isinstance(content, (bytes, bytearray)):
        path.write_bytes(bytes(content))
    else:
        path.write_text(content, encoding="utf-8", newline="")
    return path


def _error(path):
    with pytest.raises(InputError) as err:
        read_star_csv(path)
    msg = str(err.value)
    assert str(path) in msg and "\n" not in msg, msg
    return err.value


# --------------------------------------------------------------------------- good files
def test_good_file_sorted_brightest_first(tmp_path):
    path = _write(tmp_path, "x,y,flux\n10.5,20.25,100\n1,2,300\n3,4,200\n")
    xy, flux = read_star_csv(path)
    assert xy.shape == (3, 2) and flux.shape == (3,)
    assert flux.tolist() == [300.0, 200.0, 100.0]
    assert xy.tolist() == [[1.0, 2.0], [3.0, 4.0], [10.5, 20.25]]
    assert xy.dtype == np.float64 and xy.flags.c_contiguous


def test_any_column_order_extra_columns_bom_crlf_spaces(tmp_path):
    text = "\ufeffID, Flux ,peak, Y,X\r\n7, 50.0, 9, 2.5, 1.5\r\n8,75,9,4.5,3.5\r\n\r\n9 ,25, 1,6.5 , 5.5\r\n"
    path = _write(tmp_path, text.encode("utf-8"))
    xy, flux = read_star_csv(path)
    assert flux.tolist() == [75.0, 50.0, 25.0]
    assert xy.tolist() == [[3.5, 4.5], [1.5, 2.5], [5.5, 6.5]]


def test_equal_fluxes_keep_file_order(tmp_path):
    xy, flux = read_star_csv(_write(tmp_path, "x,y,flux\n1,1,5\n2,2,5\n3,3,9\n4,4,5\n"))
    assert xy[:, 0].tolist() == [3, 1, 2, 4]


def test_quoted_and_exponent_values(tmp_path):
    xy, flux = read_star_csv(_write(tmp_path, 'x,y,flux,note\n"1.5e2",-3,4E3,"a, b"\n'))
    assert xy.tolist() == [[150.0, -3.0]] and flux.tolist() == [4000.0]


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4), st.floats(0, 1e7)), min_size=1, max_size=30),
       st.permutations(["x", "y", "flux", "extra"]))
def test_round_trip_random_tables(tmp_path, rows, order):
    lines = [",".join(order)]
    for x, y, f in rows:
        vals = {"x": repr(x), "y": repr(y), "flux": repr(f), "extra": "q"}
        lines.append(",".join(vals[c] for c in order))
    xy, flux = read_star_csv(_write(tmp_path, "\n".join(lines) + "\n"))
    arr = np.array(rows, float)
    order_idx = np.argsort(-arr[:, 2], kind="stable")
    assert np.array_equal(flux, arr[order_idx, 2])
    assert np.array_equal(xy, arr[order_idx, :2])


# --------------------------------------------------------------------------- bad files
def test_missing_file(tmp_path):
    err = _error(tmp_path / "nope.csv")
    assert "not found" in str(err)


def test_directory(tmp_path):
    d = tmp_path / "d.csv"
    d.mkdir()
    _error(d)


@pytest.mark.parametrize("content", ["", "\n", "   \n1,2,3\n", b"\xef\xbb\xbf"])
def test_empty_file(tmp_path, content):
    err = _error(_write(tmp_path, content))
    assert "empty" in str(err)


@pytest.mark.parametrize("content", ["x,y,flux\n", "x,y,flux", "x,y,flux\n\n  \n,,\n"])
def test_header_only(tmp_path, content):
    err = _error(_write(tmp_path, content))
    assert "no stars" in str(err)


@pytest.mark.parametrize("header,missing", [("x,y", "flux"), ("x,flux", "y"), ("a,b,c", "x"), ("1,2,3", "x"),
                                            ("xx,y,flux", "x")])
def test_missing_column(tmp_path, header, missing):
    err = _error(_write(tmp_path, header + "\n1,2,3\n"))
    assert missing in str(err) and err.field == "header"


@pytest.mark.parametrize("row,line,column", [
    ("1,2,abc", 3, "flux"), ("1,,3", 3, "y"), ("one,2,3", 3, "x"), ("1,2,3.0.0", 3, "flux"),
])
def test_non_numeric_value_names_line(tmp_path, row, line, column):
    err = _error(_write(tmp_path, f"x,y,flux\n5,6,7\n{row}\n8,9,10\n"))
    assert f"line {line}" in str(err) and err.field == column


@pytest.mark.parametrize("value", ["nan", "NaN", "inf", "-inf", "Infinity", "1e999"])
def test_non_finite_value(tmp_path, value):
    err = _error(_write(tmp_path, f"x,y,flux\n5,6,7\n1,{value},3\n"))
    assert "line 3" in str(err) and "finite" in str(err) and err.field == "y"


def test_short_row(tmp_path):
    err = _error(_write(tmp_path, "x,y,flux\n1,2,3\n4,5\n"))
    assert "line 3" in str(err)


def test_not_utf8(tmp_path):
    _error(_write(tmp_path, b"x,y,flux\n1,2,\xff\xfe\n"))


def test_nul_bytes(tmp_path):
    _error(_write(tmp_path, b"x,y,flux\n1,2\x00,3\n"))
    _error(_write(tmp_path, b"x,y\x00,flux\n1,2,3\n"))


def test_field_beyond_csv_limit(tmp_path):
    _error(_write(tmp_path, 'x,y,flux\n1,2,"' + "3" * 200_000 + '"\n'))


def test_unterminated_quote_reports_a_line(tmp_path):
    # an open quote swallows the rest of the file: no InputError other than "not a number" / "no stars"
    err = _error(_write(tmp_path, 'x,y,flux\n1,2,"3\n4,5,6\n'))
    assert "line" in str(err)


def test_path_with_nul_byte(tmp_path):
    with pytest.raises(InputError):
        read_star_csv(str(tmp_path / "a\x00b.csv"))


# --------------------------------------------------------------------------- fuzzing
_FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _ok_or_input_error(path):
    try:
        xy, flux = read_star_csv(path)
    except InputError as exc:
        assert "\n" not in str(exc) and str(path) in str(exc)
        return
    assert xy.ndim == 2 and xy.shape[1] == 2 and len(xy) == len(flux) >= 1
    assert np.all(np.isfinite(xy)) and np.all(np.isfinite(flux))
    assert np.all(np.diff(flux) <= 0)


@_FUZZ
@given(st.binary(max_size=400))
def test_fuzz_bytes(tmp_path, data):
    _ok_or_input_error(_write(tmp_path, data))


@_FUZZ
@given(st.text(max_size=400))
def test_fuzz_text(tmp_path, text):
    _ok_or_input_error(_write(tmp_path, text))


cell = st.one_of(st.sampled_from(["x", "y", "flux", "", " ", "nan", "inf", "-0", "1e5", '"', '"1"', "1,2", "\x00"]),
                 st.floats(allow_nan=True).map(repr), st.integers().map(str), st.text(max_size=5))


@_FUZZ
@given(st.lists(st.lists(cell, max_size=6), max_size=8),
       st.sampled_from(["\n", "\r\n", "\r", "\u2028", "\x0c"]))
def test_fuzz_csv_like(tmp_path, rows, newline):
    text = newline.join(",".join(r) for r in [["x", "y", "flux"]] + rows)
    _ok_or_input_error(_write(tmp_path, text))

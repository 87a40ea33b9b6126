import io
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from xrloc_core.errors import MeasurementError
from xrloc_core.measurement import Fix, Measurement, parse_measurement, read_measurements, write_jsonl

GOOD = {"tag": "t1", "seq": 17, "t": 12.34, "toa": [1e-9, 2e-9, None, 4e-9, 5e-9, 6e-9],
        "phase": [0.1, None, 0.3, 0.4, 0.5, -3.0]}


def line(**over):
    d = dict(GOOD)
    d.update(over)
    return json.dumps(d)


def test_good_line_parses_with_nan_for_missing_and_ignores_extras():
    m = parse_measurement(line(rssi=-80, extra={"x": 1}), 6)
    assert (m.tag, m.seq, m.t) == ("t1", 17, 12.34)
    assert math.isnan(m.toa[2]) and math.isnan(m.phase[1])
    assert m.n_toa == 5 and m.n_phase == 5
    assert m.toa.dtype == np.float64


@pytest.mark.parametrize("text,reason", [
    ("{", "not valid JSON"),
    ("[1, 2]", "expected a JSON object"),
    (line(tag=""), "'tag'"),
    (line(tag=None), "'tag'"),
    (line(seq=-1), "'seq'"),
    (line(seq=1.5), "'seq'"),
    (line(seq=True), "'seq'"),
    (line(t="now"), "'t'"),
    (line(toa=[1.0] * 5), "5 entries"),
    (line(phase=[0.0] * 7), "7 entries"),
    (line(toa="1,2,3"), "'toa' must be a list"),
    (line(phase=[0, 0, 0, "x", 0, 0]), "phase[3]"),
    ('{"tag": "a", "seq": 1, "t": NaN, "toa": [], "phase": []}', "not valid JSON"),
    (line(toa=None), "'toa' must be a list"),
])
def test_bad_lines_say_why(text, reason):
    with pytest.raises(MeasurementError) as info:
        parse_measurement(text, 6, line=7)
    assert reason in str(info.value)
    assert info.value.line == 7 and str(info.value).startswith("line 7: ")


def test_missing_field():
    d = dict(GOOD)
    del d["phase"]
    with pytest.raises(MeasurementError, match="missing field 'phase'"):
        parse_measurement(json.dumps(d), 6)


def test_reader_stops_at_first_bad_line_with_its_number():
    text = "\n".join([line(seq=1), "", line(seq=2), "garbage", line(seq=3)]) + "\n"
    got = []
    with pytest.raises(MeasurementError) as info:
        for m in read_measurements(io.StringIO(text), 6):
            got.append(m.seq)
    assert got == [1, 2] and info.value.line == 4


def test_reader_skip_bad_counts_and_keeps_the_rest():
    text = "\n".join([line(seq=1), "garbage", line(seq=2, toa=[1]), line(seq=3)])
    errs: list[MeasurementError] = []
    seqs = [m.seq for m in read_measurements(io.StringIO(text), 6, skip_bad=True, errors=errs)]
    assert seqs == [1, 3]
    assert [e.line for e in errs] == [2, 3]


def test_round_trip_measurement_and_fix():
    m = parse_measurement(line(point="p1"), 6)
    buf = io.StringIO()
    write_jsonl([m], buf)
    back = parse_measurement(buf.getvalue(), 6)
    np.testing.assert_array_equal(back.toa, m.toa)
    np.testing.assert_array_equal(back.phase, m.phase)
    assert back.point == "p1"
    f = Fix("t1", 3, 1.0, 1.5, 2.0, 0.0, 0.1, -0.2, ((1e-4, 0.0), (0.0, 4e-4)), "tracking")
    d = json.loads(json.dumps(f.to_json()))
    assert d["x"] == 1.5 and d["cov"] == [[1e-4, 0.0], [0.0, 4e-4]] and d["state"] == "tracking"


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=5),
    lambda children: st.lists(children, max_size=7) | st.dictionaries(st.text(max_size=6), children, max_size=6),
    max_leaves=20)


@settings(max_examples=300, deadline=None)
@given(json_values)
def test_any_json_value_parses_or_raises_measurement_error(value):
    try:
        m = parse_measurement(json.dumps(value), 6, line=1)
    except MeasurementError as exc:
        assert exc.line == 1
    else:
        assert isinstance(m, Measurement) and m.toa.shape == (6,)


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=200))
def test_any_text_parses_or_raises_measurement_error(text):
    try:
        parse_measurement(text, 6)
    except MeasurementError:
        pass


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_corrupted_valid_lines_never_escape_as_other_errors(data):
    text = line(seq=data.draw(st.integers(0, 10**6)))
    k = data.draw(st.integers(0, len(text) - 1))
    mutated = text[:k] + data.draw(st.text(max_size=3)) + text[k + data.draw(st.integers(0, 4)):]
    lines = [line(seq=1), mutated, line(seq=2)]
    errs: list[MeasurementError] = []
    text = "\n".join(lines)
    seqs = [m.seq for m in read_measurements(io.StringIO(text), 6, skip_bad=True, errors=errs)]
    # the valid neighbours always survive, whatever happened to the middle line, and every
    # non-blank line is accounted for as either a measurement or a counted error
    assert seqs[0] == 1 and seqs[-1] == 2
    assert len(seqs) + len(errs) == sum(1 for t in io.StringIO(text) if t.strip())


def test_toas_not_in_seconds_are_refused():
    ns = [3.0, 3.2, None, 3.9, 4.1, 4.6]  # nanoseconds given as plain numbers
    with pytest.raises(MeasurementError, match="give TOAs in seconds"):
        parse_measurement(line(toa=ns), 6)
    ok = [1000.0 + 1e-9 * k for k in range(6)]  # a large common offset is fine
    assert parse_measurement(line(toa=ok), 6).n_toa == 6


def test_json_errors_give_one_line_number_and_a_column():
    with pytest.raises(MeasurementError) as info:
        parse_measurement('{"tag": "a" "seq": 1}', 6, line=4)
    assert str(info.value) == "line 4: not valid JSON: Expecting ',' delimiter at column 13"
    d = dict(GOOD)
    del d["t"]
    with pytest.raises(MeasurementError, match="missing field 't'"):
        parse_measurement(json.dumps(d), 6)


@pytest.mark.parametrize("text", [
    '{"tag": "a", "seq": 1, "t": 0.5, "toa": [1e-9, 2e-9, 3e-9], "phase": [0.1, -0.2, 3.0]}',
    '{"tag": "a", "seq": 1, "t": 0.5, "toa": [1e-9, null, 0], "phase": [0.1, null, 1]}',
    '{"tag": "a", "seq": 1, "t": 0.5, "toa": [1e-9, 2e-9, 1e999], "phase": [0.1, 0.2, 0.3]}',
    '{"tag": "a", "seq": 1, "t": 0.5, "toa": [1e-9, true, 3e-9], "phase": [0.1, 0.2, 0.3]}',
    '{"tag": "a", "seq": 1, "t": 0.5, "toa": [1e-9, "2e-9", 3e-9], "phase": [0.1, 0.2, 0.3]}',
    '{"tag": "a", "seq": 1, "t": 0.5, "toa": [0.0, 2.0, 3e-9], "phase": [0.1, 0.2, 0.3]}',
    '{"tag": "a", "seq": 1, "t": NaN, "toa": [1e-9, 2e-9, 3e-9], "phase": [0.1, 0.2, 0.3]}',
    '{"tag": "a", "seq": 1, "t": 0.5, "toa": [1e-9, 2e-9], "phase": [0.1, 0.2, 0.3]}',
    '{"tag": "a", "seq": 1, "t": 0.5, "toa": [1e-9, 2e-9, 3e-9]',
])
def test_orjson_parsing_accepts_and_refuses_what_the_standard_parser_does(text):
    import orjson

    from xrloc_core.measurement import MeasurementError, parse_measurement

    def parse(**kw):
        try:
            m = parse_measurement(text, 3, 7, **kw)
        except MeasurementError as exc:
            assert exc.line == 7
            return None
        return m.tag, m.seq, m.t, m.toa.tolist(), np.isnan(m.phase).tolist()

    a, b = parse(), parse(loads=orjson.loads)
    assert (a is None) == (b is None)
    if a is not None:
        assert a[:3] == b[:3] and np.allclose(a[3], b[3], equal_nan=True) and a[4] == b[4]

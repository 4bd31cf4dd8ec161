"""The schedule data type (torchcont/actuation/schedule.py): JSON round trips and malformed files."""

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from torchcont.actuation.schedule import Pulse, Schedule, ScheduleLimits, Step

N = 30
LIM = ScheduleLimits()


@st.composite
def schedules(draw):
    cap = draw(st.integers(1, 8))
    limits = ScheduleLimits(max_open_valves=cap, min_pulse_ms=draw(st.integers(1, 50)))
    lengths = st.floats(limits.min_length_mm, limits.max_length_mm, allow_nan=False)
    steps = []
    for _ in range(draw(st.integers(0, 6))):
        airbags = draw(st.lists(st.integers(0, N - 1), unique=True, max_size=cap))
        pulses = tuple(
            Pulse(a, draw(st.sampled_from(("inflate", "deflate"))), draw(st.integers(limits.min_pulse_ms, 20_000)))
            for a in airbags
        )
        after = draw(st.none() | st.lists(lengths, min_size=N, max_size=N).map(tuple))
        steps.append(Step(pulses=pulses, lengths_mm=after, settle_ms=draw(st.integers(0, 5000))))
    int64 = st.integers(-(2**63) + 1, 2**63 - 1)  # the JSON reader's integer range (torchcont._io)
    meta = draw(st.dictionaries(st.text(max_size=8), int64 | st.text(max_size=8), max_size=3))
    initial = tuple(draw(st.lists(lengths, min_size=N, max_size=N)))
    return Schedule(n_airbags=N, steps=tuple(steps), initial_lengths_mm=initial, limits=limits, metadata=meta)


@settings(max_examples=60, deadline=None)
@given(schedules())
def test_json_round_trip(s):
    back = Schedule.from_json(s.to_json())
    assert back == s and back.metadata == s.metadata
    assert back.total_ms == s.total_ms and back.n_pulses == s.n_pulses
    assert Schedule.from_json(s.to_json(indent=1)) == s


def test_save_load_is_atomic_and_table_lists_every_pulse(tmp_path):
    s = Schedule(
        n_airbags=N,
        initial_lengths_mm=(67.5,) * N,
        steps=(Step(pulses=(Pulse(0, "inflate", 120), Pulse(4, "deflate", 80)), settle_ms=10), Step(settle_ms=500)),
    )
    p = tmp_path / "s.json"
    s.save(p)
    assert Schedule.load(p) == s
    assert [q.name for q in tmp_path.iterdir()] == ["s.json"]
    table = s.table()
    assert "inflate" in table and "deflate" in table and "(wait)" in table
    assert "2 steps, 2 pulses, 0.63 s" in table


def good() -> dict:
    return Schedule(
        n_airbags=N, initial_lengths_mm=(67.5,) * N, steps=(Step(pulses=(Pulse(3, "inflate", 100),)),)
    ).to_dict()


def mutate(fn) -> str:
    d = good()
    fn(d)
    return json.dumps(d)


@pytest.mark.parametrize(
    "text, message",
    [
        ("{", "not valid JSON"),
        ("[]", "must be a JSON object"),
        (mutate(lambda d: d.update(format="x")), "not a torchcont schedule"),
        (mutate(lambda d: d.update(version=99)), "unsupported schedule version"),
        (mutate(lambda d: d.pop("steps")), "malformed schedule: no 'steps'"),
        (mutate(lambda d: d["steps"][0]["pulses"][0].pop("open_ms")), "step 0 pulse 0: no 'open_ms'"),
        (mutate(lambda d: d["steps"][0]["pulses"][0].update(open_ms=1.5)), "open_ms must be an integer, got 1.5"),
        (mutate(lambda d: d["steps"][0]["pulses"][0].update(open_ms=5)), r"step 0 pulse 0: open_ms must be"),
        (mutate(lambda d: d["steps"][0]["pulses"][0].update(action="vent")), "action must be one of"),
        (mutate(lambda d: d["steps"][0]["pulses"][0].update(airbag=30)), r"airbag must be an integer in \[0, 30\)"),
        (
            mutate(lambda d: d["steps"][0]["pulses"].append({"airbag": 3, "action": "deflate", "open_ms": 50})),
            "airbag 3 has two valves in one step",
        ),
        (
            mutate(
                lambda d: d["steps"][0]["pulses"].extend(
                    {"airbag": k, "action": "inflate", "open_ms": 50} for k in range(10, 16)
                )
            ),
            "7 valves open at once, the limit is 6",
        ),
        (mutate(lambda d: d.update(initial_lengths_mm=[67.5] * 29)), "initial_lengths_mm must have 30 values"),
        (mutate(lambda d: d["initial_lengths_mm"].__setitem__(5, 120.0)), r"initial_lengths_mm\[5\] = 120.000 mm"),
        (mutate(lambda d: d["steps"][0].update(lengths_mm=[67.5] * 29 + [None])), r"lengths_mm\[29\] must be a finite"),
        (mutate(lambda d: d["limits"].update(max_open_valves=0)), "inconsistent schedule limits"),
        (mutate(lambda d: d["limits"].update(bogus=1)), r"limits: unknown keys \['bogus'\]"),
        (mutate(lambda d: d["steps"][0].update(settle_ms=-1)), "settle_ms must be an integer ≥ 0"),
        # hostile input: one ValueError each, never OverflowError / RecursionError / a silent conversion
        (mutate(lambda d: d["steps"][0].update(settle_ms=1.0)).replace("1.0", "1e999"), "out of the float64 range"),
        (mutate(lambda d: d["steps"][0].update(settle_ms=1.0)).replace("1.0", "Infinity"), "not a finite number"),
        (mutate(lambda d: d["steps"][0]["pulses"][0].update(open_ms=10**30)), "integer .* is out of range"),
        ("[" * 100_000 + "]" * 100_000, "nested more than 64 levels"),
        ('{"a":' * 70 + "1" + "}" * 70, "nested more than 64 levels"),
        (mutate(lambda d: d["initial_lengths_mm"].__setitem__(0, "67.5")), r"initial_lengths_mm\[0\] must be a finite"),
        (mutate(lambda d: d["initial_lengths_mm"].__setitem__(0, True)), r"initial_lengths_mm\[0\] must be a finite"),
        (mutate(lambda d: d["steps"][0]["pulses"][0].update(airbag=True)), "airbag must be an integer, got True"),
        (mutate(lambda d: d["limits"].update(max_open_valves="6")), "limits.max_open_valves must be an integer"),
        (mutate(lambda d: d["limits"].update(min_length_mm=False)), "limits.min_length_mm must be a finite number"),
        (mutate(lambda d: d.update(steps=5)), "steps must be an array"),
        (mutate(lambda d: d.update(initial_lengths_mm="67.5")), "initial_lengths_mm must be an array of numbers"),
        (b"\xff\xfe{", "not UTF-8"),
    ],
)
def test_malformed_schedules_are_rejected_with_clear_messages(tmp_path, text, message):
    p = tmp_path / "bad.json"
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(ValueError, match=message) as exc:
        Schedule.load(p)
    assert str(p) in str(exc.value)  # the message names the file


def test_unreadable_file():
    with pytest.raises(ValueError, match="cannot read schedule"):
        Schedule.load("/nonexistent/schedule.json")

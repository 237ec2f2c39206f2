"""Issue 25 item 1 and issue 27 item 3: every quantity that sets a node's memory or time has a named limit, checked
where the value enters (the scenario's validation, every decoder), refused in one line that names the limit; and a
misspelled key inside a known section is refused with the nearest valid key suggested."""

from __future__ import annotations

import json
import resource
import time

import pytest

from pide import scenario as scn
from pide.delay_state import OutletHistory
from pide.scenario import Scenario, ScenarioError, load_scenario
from pide_cli.main import main
from services import schema
from services.enums import Reason
from tests import stamped

FUNCTIONS = """[functions]
c = "20*(1-s)"
f = "5*cos(2*pi*s) + 5*sin(2*pi*q)"
tau = "{tau}"
x0 = "5*cos(4*arccos(s-0.2))"
"""


def _run(capsys, *argv) -> tuple[int, str]:
    """``pide ARGV`` in this process: (exit status, stderr), checked to be one line without a traceback."""
    code = main(list(argv))
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip() and "warning" not in ln]
    assert "Traceback" not in err and "Error:" not in err, err
    if code == 2:
        assert len(lines) == 1, err
    return code, err.strip()


def _toml(tmp_path, rest: str = "", tau: str = "0.5*exp(-1.6*s)", name: str = "s.toml") -> str:
    p = tmp_path / name
    p.write_text(FUNCTIONS.format(tau=tau) + rest)
    return str(p)


# ----------------------------------------------------------------------------- strict keys (issue 27 item 3)

@pytest.mark.parametrize("rest, bad, near", [
    ("[time]\nTt = 4.0\n", "'Tt'", "'T'"),
    ("[time]\ncontroll_period = 0.01\n", "'controll_period'", "'control_period'"),
    ("[plant]\nshceme = 'characteristics'\n", "'shceme'", "'scheme'"),
    ("[plant]\ncell = 400\n", "'cell'", "'cells'"),
    ("[plant]\ndelaystate = 'grid'\n", "'delaystate'", "'delay_state'"),
    ("[grid]\nnn = 40\n", "'nn'", "'n'"),
    ("[functions]\ntaus = '1'\n", None, None),   # (a duplicate [functions] table: invalid TOML, also one line)
])
def test_a_misspelled_key_in_a_section_is_refused_naming_the_nearest(capsys, tmp_path, rest, bad, near):
    code, err = _run(capsys, "simulate", "--scenario", _toml(tmp_path, rest))
    assert code == 2, err
    if bad is not None:
        assert f"unknown key in [{rest[1:rest.index(']')]}] {bad}" in err and f"did you mean {near}?" in err, err


def test_tt_is_refused_naming_t_also_from_a_runmeta():
    """The same rule for a scenario that arrives in a RunMeta (the recorder and the controller decode it)."""
    sc = load_scenario("paper-d2")
    d = sc.to_dict()
    d["time"]["Tt"] = 4.0
    with pytest.raises(ScenarioError, match=r"unknown key in \[time\] 'Tt'; did you mean 'T'\?"):
        Scenario.from_dict(d)
    payload = stamped.encode_meta("r", d, n=sc.n, control_period=sc.control_period, steps=sc.steps, mode="lockstep")
    with pytest.raises(schema.SchemaError, match="did you mean 'T'") as err:
        schema.decode_meta(payload)
    assert err.value.reason is Reason.INVALID_SCENARIO


def test_an_unknown_top_level_key_suggests_the_nearest():
    d = load_scenario("paper-d2").to_dict()
    d["plants"] = {}
    with pytest.raises(ScenarioError, match=r"unknown top-level key 'plants'; did you mean 'plant'\?"):
        Scenario.from_dict(d)


def test_the_written_scenario_reads_back():
    """What ``to_dict`` writes (with ``domain`` and ``plant.dt = None``) is not refused by the strict keys."""
    for name in scn.preset_names():
        sc = load_scenario(name)
        assert Scenario.from_dict(json.loads(json.dumps(sc.to_dict()))).validate().to_dict() == sc.to_dict()


# ----------------------------------------------------------------------------- scenario limits (issue 25 item 1)

CASES = [
    # (what, toml after [functions], tau, the limit named)
    ("tau = 1e12 on the characteristics plant", "[plant]\nscheme = 'characteristics'\n", "1e12", "MAX_HISTORY_LEN"),
    ("plant.cells = 20000", "[plant]\nscheme = 'characteristics'\ncells = 20000\n", "0.5*exp(-1.6*s)",
     "MAX_PLANT_CELLS"),
    ("T * M outlet samples", "[time]\nT = 20000.0\n[plant]\nscheme = 'characteristics'\ncells = 2000\n",
     "0.5*exp(-1.6*s)", "MAX_OUTLET_SAMPLES"),
    ("upwind steps per control period", "", "5e-5", "MAX_SUBSTEPS"),
    ("averaged sensors on the grid delay state", "[grid]\nn = 100\n[plant]\nscheme = 'characteristics'\n"
     "cells = 2000\nsensor = 'average'\ndelay_state = 'grid'\n", "10", "MAX_LAG_WEIGHTS"),
    ("a delay that oscillates fast", "[plant]\nscheme = 'characteristics'\ncells = 2000\n", "2 + sin(3000*s)",
     "MAX_SOURCE_NODES"),
    ("T / control_period", "[time]\nT = 1e6\n", "0.5*exp(-1.6*s)", "10,000,000 per run"),
]


@pytest.mark.parametrize("what, rest, tau, limit", CASES, ids=[c[0] for c in CASES])
def test_a_scenario_beyond_a_limit_is_refused_in_one_line_naming_it(capsys, tmp_path, what, rest, tau, limit):
    """Each is refused by the validation in well under a second, before an array is built (no MemoryError)."""
    t0 = time.perf_counter()
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    code, err = _run(capsys, "simulate", "--scenario", _toml(tmp_path, rest, tau=tau))
    assert code == 2 and limit in err, err
    assert time.perf_counter() - t0 < 5.0
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0 < 100 * 1024   # kB: nothing large was built


def test_the_limits_also_refuse_the_overrides(capsys):
    code, err = _run(capsys, "simulate", "--scheme", "characteristics", "--plant-cells", "20000")
    assert code == 2 and "MAX_PLANT_CELLS" in err


def test_a_scenario_at_the_limits_is_accepted():
    sc = load_scenario("paper-d2", scheme="characteristics", plant_cells=scn.MAX_PLANT_CELLS, sensor="average")
    assert sc.history_length() == 1001   # ceil(0.5 * 2000) + 1


def test_a_toml_nested_30000_deep_is_one_line(capsys, tmp_path):
    p = tmp_path / "deep.toml"
    p.write_text("a = " + "[" * 30000 + "]" * 30000 + "\n")
    code, err = _run(capsys, "simulate", "--scenario", str(p))
    assert code == 2 and "nested more than 8 deep" in err and "MAX_NESTING" in err, err


def test_nesting_inside_a_section_is_refused_without_recursion():
    d = load_scenario("paper-d2").to_dict()
    v: list = []
    for _ in range(100_000):
        v = [v]
    d["description"] = v
    with pytest.raises(ScenarioError, match="MAX_NESTING"):
        Scenario.from_dict(d)


def test_a_scenario_file_over_the_size_limit_is_refused_before_it_is_read(capsys, tmp_path):
    p = tmp_path / "big.toml"
    p.write_bytes(b"#" * (scn.MAX_SCENARIO_BYTES + 1))
    code, err = _run(capsys, "simulate", "--scenario", str(p))
    assert code == 2 and "MAX_SCENARIO_BYTES" in err and f"{scn.MAX_SCENARIO_BYTES + 1:,} bytes" in err, err


# ----------------------------------------------------------------------------- decoders

def _history_meta(**over):
    sc = load_scenario("paper-d2", scheme="characteristics")
    kw = dict(n=sc.n, control_period=sc.control_period, steps=sc.steps, mode="lockstep", scheme=sc.scheme,
              domain=sc.domain, delay_state="history", history_len=sc.history_length(),
              history_dt=1.0 / sc.plant_cells)
    kw.update(over)
    return sc, stamped.encode_meta("r", sc.to_dict(), **kw)


def test_a_runmeta_history_len_must_equal_what_its_scenario_implies():
    sc, ok = _history_meta()
    meta = schema.decode_meta(ok)
    assert meta.history_len == sc.history_length() == 101
    for over, fragment in (({"history_len": 50_000_000}, "MAX_HISTORY_LEN"),
                           ({"history_len": 2**32 - 1}, "MAX_HISTORY_LEN"),
                           ({"history_len": 102}, "its scenario implies 101"),
                           ({"history_len": 202, "history_dt": 0.0025}, "its scenario implies 101")):
        with pytest.raises(schema.SchemaError, match=fragment) as err:
            schema.decode_meta(_history_meta(**over)[1])
        assert err.value.reason is Reason.ARRAY_SIZE


@pytest.mark.parametrize("decode, type_name", [
    (schema.decode_state, "State"), (schema.decode_control, "Control"), (schema.decode_meta, "RunMeta"),
    (schema.decode_event, "Event"), (schema.decode_summary, "NodeSummary"),
])
def test_a_payload_over_its_size_limit_is_refused_before_it_is_parsed(decode, type_name):
    payload = b"\x00" * (schema.MAX_PAYLOAD[type_name] + 1)
    with pytest.raises(schema.SchemaError, match="MAX_PAYLOAD") as err:
        decode(payload)
    assert err.value.reason is Reason.OUT_OF_RANGE


def test_the_largest_valid_state_fits_its_size_limit():
    import numpy as np

    n = scn.MAX_N
    payload = stamped.encode_state("r", 0, 0.0, np.ones(n + 1), np.zeros(n + 1), np.zeros((n + 1, n + 1)))
    assert len(payload) <= schema.MAX_PAYLOAD["State"]
    assert schema.decode_state(payload, n=n).n == n
    longest = OutletHistory(np.zeros(scn.MAX_HISTORY_LEN), 1e-3)
    payload = stamped.encode_state("r", 0, 0.0, np.ones(n + 1), np.zeros(n + 1), longest)
    assert len(payload) <= schema.MAX_PAYLOAD["State"]
    assert schema.decode_state(payload, n=n).history.length == scn.MAX_HISTORY_LEN

"""The docs match the nodes: the option tables of docs/SERVICE.md against the parsers, every refusal reason and
event kind of the code in docs/SERVICE.md, and the eight places where an independent client written from
docs/SERVICE.md alone found the docs and the nodes apart (issue 27), each checked against the code."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from pide.norms import l2_norm
from pide.scenario import load_scenario
from pide_cli.main import COMMANDS, build_parser
from plant_sim import make_plant
from services import keys, schema
from services import pide_pb2 as pb
from services.enums import NodeStatus, Reason

import stamped  # noqa: E402  (tests/ is on sys.path)

ROOT = Path(__file__).resolve().parents[1]
SERVICE = (ROOT / "docs" / "SERVICE.md").read_text()
CODE_DIRS = ("services", "plant_sim", "controller", "recorder", "pide_cli", "training")


def _table(text: str, header: str) -> list[list[str]]:
    """The rows (cells) of the markdown table whose header line starts with ``header``."""
    lines = text.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith(header))
    rows = []
    for ln in lines[start + 2:]:
        if not ln.startswith("|"):
            break
        rows.append([c.strip() for c in ln.strip().strip("|").split(" | ")])
    return rows


def _rows(text: str, header: str) -> list[list[str]]:
    """The rows of every markdown table whose header line starts with ``header``."""
    out, rest = [], text
    while header in rest:
        out += _table(rest, header)
        rest = rest[rest.index(header) + len(header):]
    return out


def _ticked(cell: str) -> set[str]:
    return set(re.findall(r"`([^`]+)`", cell))


# ----------------------------------------------------------------------------- reasons and event kinds
def test_every_refusal_reason_of_the_code_is_in_the_reasons_table():
    documented = set().union(*(_ticked(r[0]) for r in _table(SERVICE, "| reason | refused because |")))
    assert {r.value for r in Reason} - documented == set()
    assert documented - {r.value for r in Reason} == set()          # and nothing that is not one


def _event_kinds_in_code() -> dict[str, str]:
    """kind -> a file that emits it: every literal kind given to ``note``/``_note``/``_reject``."""
    pats = [r'\.note\(\s*[^,()]+,\s*LogLevel\.\w+,\s*"([a-z_]+)"', r'_note\(\s*LogLevel\.\w+,\s*"([a-z_]+)"',
            r'_reject\(\s*(?:[^,()"]+,\s*)?"([a-z_]+)"', r'\bkind="([a-z_]+)"']
    out: dict[str, str] = {}
    for d in CODE_DIRS:
        for f in sorted((ROOT / d).rglob("*.py")):
            text = f.read_text()
            for p in pats:
                for m in re.finditer(p, text):
                    out.setdefault(m.group(1), str(f.relative_to(ROOT)))
    return out


def test_every_event_kind_of_the_code_is_in_the_event_table():
    kinds = _event_kinds_in_code()
    assert {"fallback_hold", "recovered", "rejected_state", "rejected_sample", "callback_error"} <= set(kinds)
    documented = set().union(*(_ticked(r[0]) for r in _table(SERVICE, "| kind | sender | meaning |")))
    missing = {k: f for k, f in kinds.items() if k not in documented}
    assert missing == {}, f"event kinds emitted but not in docs/SERVICE.md: {missing}"


def test_every_status_is_documented():
    row = next(r for r in _rows(SERVICE, "| # | field | type | meaning |") if r[1] == "status")
    assert {s.value for s in NodeStatus} == _ticked(row[3]) - {"below"}


# ----------------------------------------------------------------------------- option tables
def _options(cmd: str) -> dict[str, object]:
    p = build_parser([cmd]).command_parser
    return {o: a.default for a in p._actions for o in a.option_strings}


#: the defaults the command table gives in words or units instead of the parser's value
WORDED = {("recorder", "--chunk-size"): ("512 KiB", 512 * 1024)}
#: parentheses after an option that say where it applies, not its default
NOT_DEFAULTS = {("controller", "--kernel-n")}


def _norm(v) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


@pytest.mark.parametrize("cmd", ["plant", "controller", "recorder", "up", "fleet", "router", "replay"])
def test_the_command_table_names_only_real_options_with_their_real_defaults(cmd):
    row = next(r for r in _table(SERVICE, "| command | what, main options |")
               if r[0].split("`")[1].split()[:2] == ["pide", cmd])
    opts = _options(cmd)
    # every option the row names exists
    named = set(re.findall(r"`(--[a-z][a-z0-9-]*)", row[1]))
    assert named and named - set(opts) == set(), f"pide {cmd}: not options: {named - set(opts)}"
    # every "`--opt VALUE` (default)" says the parser's default
    for m in re.finditer(r"`(--[a-z][a-z0-9-]*)(?: [^`]*)?` \(([^)]*)\)", row[1]):
        opt, said = m.group(1), m.group(2).split(":")[0].split(",")[0].strip()
        said = re.sub(r"^default\s+", "", said).strip("`")
        default = opts[opt]
        if said.startswith("env ") or (cmd, opt) in NOT_DEFAULTS:      # an environment fallback, a scope
            continue
        if (cmd, opt) in WORDED:
            words, value = WORDED[(cmd, opt)]
            assert said == words and default == value, (cmd, opt, said, default)
        elif default is None:
            assert said.startswith("none"), (cmd, opt, said)
        else:
            assert said == _norm(default), f"pide {cmd} {opt}: the docs say ({said}), the parser {default!r}"


@pytest.mark.parametrize("cmd", ["plant", "fleet", "up", "controller", "recorder", "replay"])
def test_every_option_of_a_node_command_is_documented_somewhere(cmd):
    docs = "".join((ROOT / "docs" / f).read_text() for f in ("SERVICE.md", "GUIDE.md", "SECURITY.md",
                                                              "FOXGLOVE.md", "RELIABILITY.md"))
    docs += (ROOT / "README.md").read_text() + (ROOT / "deploy" / "README.md").read_text()
    missing = sorted(o for o in _options(cmd) if o.startswith("--") and o != "--help"
                     and not re.search(re.escape(o) + r"(?![a-z0-9-])", docs))
    assert missing == [], f"pide {cmd}: options in no doc: {missing}"


def test_the_guide_lists_every_command():
    guide = (ROOT / "docs" / "GUIDE.md").read_text()
    table = " ".join(r[0] for r in _table(guide, "| command | what it does |"))
    assert [c for c in COMMANDS if f"pide {c}" not in table and c not in table] == []


# ----------------------------------------------------------------------------- the eight differences
def test_1_x0_with_averaged_sensors_is_the_average_not_the_boundary_value():
    sc = load_scenario("paper-d2", scheme="characteristics", sensor="average", T=0.05)
    plant = make_plant(sc)
    obs = plant.observe()
    x0 = sc.problem.x0(np.linspace(0.0, 1.0, plant.M + 1))
    r = plant.M // sc.n
    w = 1.0 - np.arange(r + 1) / r                    # the hat over [0, 1/n], one-sided at s = 0
    assert obs.x[0] == pytest.approx(float(w @ x0[: r + 1] / w.sum()), rel=1e-12)
    assert obs.x[0] != pytest.approx(float(sc.problem.x0(np.array([0.0]))[0]), rel=1e-3)
    plant.step(0.25)
    assert plant.observe().x[0] != 0.25                 # not the held boundary value
    point = make_plant(load_scenario("paper-d2", scheme="characteristics", sensor="point", T=0.05))
    point.step(0.25)
    assert point.observe().x[0] == 0.25                 # with point sensors it is
    row = next(r for r in _table(SERVICE, "| # | field | type | meaning |") if r[1] == "x")
    assert 'sensor = "average"' in row[3] and "`u_applied`" in row[3] and "at seq 0 `x0(0)`" in row[3]


def test_2_the_pide_run_record_has_exactly_the_documented_keys():
    from recorder.node import run_metadata

    written: dict[str, dict] = {}
    sc = load_scenario("paper-d2", T=0.05)
    meta = schema.decode_meta(stamped.encode_meta("r", sc.to_dict(), n=sc.n, control_period=sc.control_period,
                                                  steps=sc.steps, mode="lockstep", rate_hz=0.0, scheme=sc.scheme,
                                                  domain=sc.domain))
    written["pide.run"] = run_metadata(meta)
    para = SERVICE[SERVICE.index("metadata records: **`pide.run`**"):]
    para = para[: para.index("**`pide.recorder`**")]
    assert set(written["pide.run"]) == _ticked(para) - {"pide.run", "instance"}


def test_3_a_packed_array_split_over_two_fields_is_refused_as_array_size():
    sc = load_scenario("paper-d2", T=0.05)
    obs = make_plant(sc).observe()
    good = stamped.encode_state("r", 0, 0.0, obs.tau, obs.x, obs.u)
    msg = pb.State.FromString(good)
    x = msg.x
    # field 7 (x) written twice, each half of the array: valid protobuf; a bytes field keeps its last occurrence
    split = good.replace(bytes([0x3A]) + _varint(len(x)) + x,
                         bytes([0x3A]) + _varint(len(x) // 2) + x[: len(x) // 2]
                         + bytes([0x3A]) + _varint(len(x) - len(x) // 2) + x[len(x) // 2:])
    assert split != good and pb.State.FromString(split).x == x[len(x) // 2:]
    with pytest.raises(schema.SchemaError) as e:
        schema.decode_state(split)
    assert e.value.reason is Reason.ARRAY_SIZE
    row = next(r for r in _table(SERVICE, "| reason | refused because |") if r[0] == "`array size`")
    assert "a packed array split over two fields" in row[1]


def _varint(v: int) -> bytes:
    out = b""
    while True:
        b, v = v & 0x7F, v >> 7
        out += bytes([b | (0x80 if v else 0)])
        if not v:
            return out


def test_4_the_versions_list_the_liveliness_key_change_and_what_an_older_node_meets():
    assert keys.alive("r", "plant", "i") == "pide/r/alive/plant/i" and keys.alive_all("r") == "pide/r/alive/*/*"
    rows = _table(SERVICE, "| version | change | a node of the older version meeting a newer one |")
    live = next(r for r in rows if "`pide/<run>/alive/<node>/<instance>`" in r[1])
    assert live[0] == "3" and "Not served" in live[2] and "`schema version`" in live[2]
    assert any("`late`" in r[1] for r in rows) and any("`plant_instance`" in r[1] for r in rows)


def _history_state(sc, **over):
    plant = make_plant(sc)
    obs = plant.observe()
    return plant, obs, stamped.encode_state("r", 0, obs.t, obs.tau, obs.x, obs.history, **over)


def test_5_history_problems_are_refused_with_the_documented_reasons():
    sc = load_scenario("paper-d2", scheme="characteristics", T=0.05)
    plant, obs, good = _history_state(sc)
    h = obs.history
    meta = schema.decode_meta(stamped.encode_meta("r", sc.to_dict(), n=sc.n, control_period=sc.control_period,
                                                  steps=sc.steps, mode="lockstep", rate_hz=0.0, scheme=sc.scheme,
                                                  domain=sc.domain, delay_state="history", history_len=h.length,
                                                  history_dt=h.dt))
    schema.decode_state(good, meta=meta)
    msg = pb.State.FromString(good)
    short = pb.State()
    short.CopyFrom(msg)
    short.history = msg.history[:-8]                   # one sample fewer than the run announced
    with pytest.raises(schema.SchemaError) as e:
        schema.decode_state(short.SerializeToString(), meta=meta)
    assert e.value.reason is Reason.ARRAY_SIZE
    both = pb.State()
    both.CopyFrom(msg)
    both.u = np.zeros((sc.n + 1) ** 2).tobytes()
    both.u_shape.extend([sc.n + 1, sc.n + 1])
    with pytest.raises(schema.SchemaError) as e:
        schema.decode_state(both.SerializeToString(), meta=meta)
    assert e.value.reason is Reason.DELAY_STATE
    table = {r[0]: r[1] for r in _table(SERVICE, "| reason | refused because |")}
    assert "a history whose length or spacing is not the run's" in table["`array size`"]
    assert "a State with both a grid `u` and a history" in table["`delay state`"]


def test_6_history_t0_is_informative_and_a_t_off_the_history_steps_is_valid():
    sc = load_scenario("paper-d2", scheme="characteristics", T=0.05)
    _, obs, good = _history_state(sc)
    msg = pb.State.FromString(good)
    msg.history_t0 = msg.history_t0 + 123.0            # not t - (H-1) dt
    msg.t = msg.t + 0.3 * msg.history_dt                # not a whole number of history steps
    st = schema.decode_state(msg.SerializeToString())
    assert st.seq == 0
    row = next(r for r in _table(SERVICE, "| # | field | type | meaning |") if r[1] == "history_t0")
    assert "a reader checks only that it is finite" in row[3] and "not a whole number of history steps" in row[3]


def test_7_x0_norm_of_the_ratios_is_the_norm_of_the_published_samples():
    from plant_sim.node import PlantRun, PlantSettings

    class _Node:
        instance, clock = "i", staticmethod(lambda: 0)

        def wall_ns(self):
            return 0

    sc = load_scenario("paper-d2", scheme="characteristics", sensor="average", T=0.05)
    run = PlantRun(_Node(), sc, "r", PlantSettings())
    averaged = make_plant(sc).observe().x
    assert run.x0_norm == pytest.approx(float(l2_norm(averaged)), rel=1e-15)
    assert run.x0_norm != pytest.approx(float(l2_norm(sc.problem.x0(np.linspace(0, 1, sc.n + 1)))), rel=1e-6)
    assert "with `--sensor average` it is the norm of the averaged\n  samples, not of `x0(s)`" in SERVICE


def test_8_the_plant_events_reasons_are_documented():
    para = SERVICE[SERVICE.index("A plant's events, by kind and reason:"):][:700]
    for kind in ("rejected_control", "stale_control", "fallback_hold", "fallback_zero", "recovered", "republish",
                 "timeout", "peer_lost"):
        assert f"`{kind}`" in para
    assert "`future seq`" in para and "`older seq`" in para


def test_every_help_line_shows_its_default():
    """``pide plant --help`` shows the default of ``--mode``, and so for every option with a default."""
    import argparse

    missing = []
    for c in COMMANDS:
        stack = [([c], build_parser([c]).command_parser)]
        while stack:
            name, p = stack.pop()
            for a in p._actions:
                if isinstance(a, argparse._SubParsersAction):
                    stack += [(name + [n], sp) for n, sp in a.choices.items()]
                elif (a.option_strings and a.default not in (None, False, argparse.SUPPRESS)
                      and not isinstance(a, (argparse._StoreTrueAction, argparse._HelpAction))
                      and "default" not in (a.help or "")):
                    missing.append((" ".join(name), a.option_strings[0]))
    assert missing == []
    mode = next(a for a in build_parser(["plant"]).command_parser._actions if "--mode" in a.option_strings)
    assert "(default: %(default)s)" in mode.help


def _command_lines(text: str):
    """(command, line) of every ``pide <command> ...`` line in the bash blocks of ``text`` (continuations
    joined)."""
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        for line in block.replace("\\\n", " ").splitlines():
            m = re.search(r"(?:^|\s)pide ([a-z]+)\b(.*)", line.split("#", 1)[0])
            if m and m.group(1) in COMMANDS:
                yield m.group(1), m.group(2)


@pytest.mark.parametrize("doc", ["docs/GUIDE.md", "README.md", "docs/SERVICE.md", "deploy/README.md"])
def test_every_option_in_a_documented_command_line_exists(doc):
    bad = []
    for cmd, rest in _command_lines((ROOT / doc).read_text()):
        sub = rest.split()
        argv = [cmd] + ([sub[0]] if cmd == "bench" and sub and not sub[0].startswith("-") else [])
        p = build_parser(argv).command_parser
        if cmd == "bench" and len(argv) == 2:
            import argparse

            sp = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
            p = sp.choices.get(argv[1], p)
        known = {o for a in p._actions for o in a.option_strings}
        bad += [(cmd, o) for o in re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*)", rest) if o not in known]
    assert bad == [], f"{doc}: options that do not exist: {bad}"

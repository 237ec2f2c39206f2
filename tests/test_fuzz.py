"""Property-based fuzzing (hypothesis) of everything that parses input from the bus or from a file.

The properties (strategies and checks) are :mod:`pide_testkit.fuzz` (shared with ``benchmarks/fuzz_long.py``,
which runs them with many more examples); here each runs with a fixed seed (``derandomize``) and a few
thousand examples in all, followed by the cases the fuzzing found.
"""

from __future__ import annotations

import numpy as np
import pytest

from pide.expr import MAX_DEPTH, Expression, ExpressionError
from pide.scenario import Scenario
from pide_testkit.fuzz import property_test
from services import keys, schema
from services import pide_pb2 as pb

#: random arrays overflow in x_rms and friends; that is expected here, not worth a warning per case
pytestmark = [pytest.mark.filterwarnings("ignore::RuntimeWarning"),
              pytest.mark.filterwarnings("ignore::SyntaxWarning")]   # ast.parse on text such as "1if"

test_state_decoder_agrees_with_protobuf_on_every_field = property_test("state_decoder_agrees")
test_state_reencoded_in_any_legal_form_decodes_the_same = property_test("state_any_encoding")
test_state_decoder_on_random_and_mutated_bytes = property_test("state_bytes")
test_control_decoder = property_test("control")
test_meta_decoder_and_the_scenario_it_carries = property_test("meta")
test_scenario_from_any_dict_raises_only_value_error = property_test("scenario_dict")
test_event_decoder = property_test("event")
test_summary_decoder = property_test("summary")
test_decode_any_and_send_times = property_test("decode_any")
test_key_parser_and_run_ids_on_any_text = property_test("key_text")
test_keys_built_from_valid_parts_parse_back = property_test("key_roundtrip")
test_expression_parser_on_random_text = property_test("expression_text")
test_expression_parser_on_random_syntax_trees = property_test("expression_tree")


def test_nesting_is_bounded_by_the_depth_limit_and_what_passes_evaluates_right():
    """The depth bound that keeps the parser and the evaluator bounded: MAX_DEPTH negations are refused, half as
    many pass and evaluate to s (an even number of negations is the identity)."""
    s = np.linspace(-1.0, 1.0, 5)
    half = MAX_DEPTH // 2 - MAX_DEPTH // 2 % 2
    np.testing.assert_array_equal(Expression("-" * half + "s")(s), s)
    try:
        Expression("-" * MAX_DEPTH + "s")
    except ExpressionError as exc:
        assert "levels deep" in str(exc)
    else:
        raise AssertionError(f"{MAX_DEPTH} nested negations were accepted")


# ----------------------------------------------------------------------------- what the fuzzing found
def test_json_numbers_beyond_the_int_digit_limit_are_a_schema_error():
    """Found by the meta property: json.loads raises a plain ValueError (not JSONDecodeError) for an integer of
    more than 4300 digits, which escaped decode_meta / decode_summary as something other than SchemaError."""
    huge = '{"a": ' + "7" * 4301 + "}"
    meta = pb.RunMeta(schema_version=2, run_id="r", scenario_json=huge, n=1, s=[0, 1], r=[0, 1], control_period=1.0,
                      mode="lockstep").SerializeToString()
    summ = pb.NodeSummary(schema_version=2, run_id="r", node="plant", status="ok", stats_json=huge).SerializeToString()
    for decode, payload in ((schema.decode_meta, meta), (schema.decode_summary, summ)):
        with pytest.raises(schema.SchemaError) as exc:
            decode(payload)
        assert exc.value.reason == "invalid json"


@pytest.mark.parametrize("section", ["functions", "grid", "time", "plant"])
def test_a_scenario_section_that_is_not_a_table_is_a_scenario_error(section):
    """Found by the scenario property: a RunMeta whose scenario has e.g. "functions": "cftaux0" raised TypeError
    (and "grid": [1] AttributeError) out of Scenario.from_dict, past the ValueError the nodes catch."""
    from pide.scenario import ScenarioError

    with pytest.raises(ScenarioError, match=rf"\[{section}\] must be a table, got a str"):
        Scenario.from_dict({"functions": {"c": "1", "f": "1", "tau": "1", "x0": "1"}, section: "cftaux0"})


@pytest.mark.parametrize("dt", [[], "0.001", True, -1.0, float("nan")])
def test_a_plant_step_that_is_not_a_positive_number_is_a_scenario_error(dt):
    """Found by benchmarks/fuzz_long.py: plant.dt = [] raised TypeError from float() in validate(), before the
    check that names the field (a RunMeta carrying it stopped the recorder like the sections above)."""
    from pide.scenario import ScenarioError

    d = {"functions": {"c": "20*(1-s)", "f": "1", "tau": "0.5", "x0": "1"}, "time": {"T": 0.05}, "plant": {"dt": dt}}
    with pytest.raises(ScenarioError, match="plant.dt must be a positive number"):
        Scenario.from_dict(d).validate()


@pytest.mark.parametrize("text", ["run\n", "pide/run\n/state", "pide/run/end/plant\n"])
def test_a_trailing_newline_is_not_part_of_a_valid_name(text):
    """Found by the key property: the chunk pattern ended in "$", which also matches before a final newline."""
    with pytest.raises(ValueError):
        keys.check_run(text) if "/" not in text else keys.parse(text)

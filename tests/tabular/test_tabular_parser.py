import numpy as np
import pytest
from tabular_testutils import DPOMDP

from decadqn_core.tabular.dpomdp_parser import parse_dpomdp, read_dpomdp
from decadqn_core.tabular.errors import DpomdpProbabilityError, DpomdpSyntaxError, ProblemFileError


def ja(model, *names):
    return model.joint_action([model.action_names[i].index(a) for i, a in enumerate(names)])


def jo(model, *names):
    return model.joint_observation([model.observation_names[i].index(o) for i, o in enumerate(names)])


def test_dectiger():
    m = read_dpomdp(DPOMDP / "dectiger.dpomdp")
    assert (m.n_agents, m.n_states, m.n_actions, m.n_observations) == (2, 2, (3, 3), (2, 2))
    assert m.state_names == ("tiger-left", "tiger-right")
    assert m.action_names[1] == ("listen", "open-left", "open-right")
    assert m.discount == 1.0 and m.values == "reward"
    np.testing.assert_allclose(m.initial, [0.5, 0.5])
    listen = ja(m, "listen", "listen")
    np.testing.assert_allclose(m.transitions[listen], np.eye(2))
    np.testing.assert_allclose(m.transitions[ja(m, "open-left", "listen")], 0.5)
    assert m.observations[listen, 0, jo(m, "hear-left", "hear-left")] == 0.7225
    assert m.observations[listen, 1, jo(m, "hear-left", "hear-right")] == 0.1275
    np.testing.assert_allclose(m.observations[ja(m, "open-left", "open-left")], 0.25)
    assert m.expected_rewards[ja(m, "open-left", "open-left"), 1] == 20
    assert m.expected_rewards[ja(m, "listen", "open-right"), 0] == 9
    assert m.expected_rewards[listen, 1] == -2


def test_broadcast_channel():
    m = read_dpomdp(DPOMDP / "broadcastChannel.dpomdp")
    assert (m.n_agents, m.n_states, m.n_actions, m.n_observations) == (2, 4, (2, 2), (2, 2))
    np.testing.assert_allclose(m.initial, [0, 0, 0, 1])  # start: S11
    send_wait = ja(m, "send", "wait")
    np.testing.assert_allclose(m.transitions[send_wait, 3], [0, 0.1, 0, 0.9])
    assert m.observations[ja(m, "send", "send"), 2, jo(m, "Collision", "Collision")] == 0.81
    assert m.expected_rewards[send_wait, 3] == 1 and m.expected_rewards[send_wait, 1] == 0


def test_recycling():
    m = read_dpomdp(DPOMDP / "recycling.dpomdp")
    assert (m.n_agents, m.n_states, m.n_actions, m.n_observations) == (2, 4, (3, 3), (2, 2))
    assert m.state_names == ("0", "1", "2", "3") and m.observation_names == (("0", "1"), ("0", "1"))
    assert m.discount == 0.9
    np.testing.assert_allclose(m.transitions[m.joint_action((1, 1)), 0], [0.49, 0.21, 0.21, 0.09])
    assert m.observations[m.joint_action((2, 0)), 2, m.joint_observation((1, 0))] == 1.0
    assert m.expected_rewards[m.joint_action((2, 2)), 0] == 5.0
    assert m.expected_rewards[m.joint_action((0, 0)), 0] == 0.0  # never written


def test_example_file_reads_leniently_and_its_overrides_apply_in_order():
    m = read_dpomdp(DPOMDP / "example.dpomdp", strict=False)
    assert (m.n_agents, m.n_states, m.n_actions, m.n_observations) == (2, 2, (3, 2), (2, 2))
    assert m.state_names == ("state-one", "s2")
    assert m.action_names == (("agent1-a1", "a12", "a13"), ("0", "1"))
    assert m.observation_names == (("0", "1"), ("hear-left", "hear-right"))
    np.testing.assert_allclose(m.initial, [1, 0])  # start exclude: s2
    T = m.transitions
    np.testing.assert_allclose(T[m.joint_action((0, 1)), 0], [0.123, 0.876])  # 'T: 1 : 0 :' joint index 1
    np.testing.assert_allclose(T[m.joint_action((0, 0)), 0], [0.11111, 0.88888])
    np.testing.assert_allclose(T[m.joint_action((1, 0))], np.eye(2))  # 'T: 2 : identity'
    np.testing.assert_allclose(T[m.joint_action((1, 1))], [[0.2222, 0.2233], [0.2244, 0.2255]])  # last wins
    np.testing.assert_allclose(T[m.joint_action((2, 1)), 1], [0.5, 0.5])  # '* * : * : * : 0.5' after 'a12 1 : s2'
    O = m.observations
    np.testing.assert_allclose(O[m.joint_action((1, 1)), 1], [0.1, 0.1, 0.1, 0.6])
    np.testing.assert_allclose(O[m.joint_action((2, 1)), 0], 0.25)  # 'O: * 1 : uniform'
    assert O[m.joint_action((0, 0)), 1, 2] == 0.9
    R = m.rewards
    np.testing.assert_allclose(R[m.joint_action((0, 0)), 1, 1], [5.3, 2352, 2.3, 1.2])  # matrix form
    np.testing.assert_allclose(R[m.joint_action((1, 0)), 1], -2)  # 'a12 0 : * ...' then 'R: 1 0: 0 ...'
    np.testing.assert_allclose(R[m.joint_action((1, 0)), 0], -100)
    np.testing.assert_allclose(R[m.joint_action((2, 1)), 1], 9)
    # the file demonstrates syntax with indices past the declared sizes
    assert [w.split(":")[0] for w in m.warnings] == ["line 199", "line 243", "line 262", "line 270", "line 273"]
    assert "action index 2 of agent 2 is out of range" in m.warnings[0]


def test_example_file_is_rejected_when_strict():
    with pytest.raises(DpomdpSyntaxError) as err:
        read_dpomdp(DPOMDP / "example.dpomdp")
    assert err.value.line == 199 and "out of range" in err.value.message
    assert "example.dpomdp, line 199" in str(err.value)


BASE = """\
agents: 2
discount: 1
values: reward
states: s0 s1
start:
uniform
actions:
a b
2
observations:
x y
1
T: * :
uniform
O: * :
uniform
R: a 0 : s0 : * : * : 1.5
"""


def with_line(number, text, base=BASE):
    lines = base.splitlines()
    lines[number - 1] = text
    return "\n".join(lines) + "\n"


def test_base_snippet_parses():
    m = parse_dpomdp(BASE)
    assert m.n_actions == (2, 2) and m.n_observations == (2, 1)
    assert m.expected_rewards[m.joint_action((0, 0)), 0] == 1.5


def test_comments_blank_lines_and_cost_values():
    text = "# a comment\n\n" + BASE.replace("values: reward", "values: cost   # trailing comment")
    m = parse_dpomdp(text)
    assert m.values == "cost" and m.expected_rewards[0, 0] == -1.5


@pytest.mark.parametrize("line, text, expected", [
    (2, "states: s0 s1", "expected 'discount:', found 'states:'"),
    (2, "discount: fast", "expected the discount factor"),
    (2, "discount: 1.5", "discount factor in [0, 1]"),
    (3, "values: money", "expected 'values: reward' or 'values: cost'"),
    (4, "states:", "expected a number of states or a list of state names"),
    (4, "states: s0 1bad", "expected a state name"),
    (1, "agents: 0", "at least one agent"),
    (6, "0.5 0.25 0.25", "expected 2 start probabilities"),
    (13, "T: a 0 : s9 : s0 : 1", "unknown state 's9'"),
    (13, "T: a 0 0 : s0 : s0 : 1", "expected 2 actions (one per agent)"),
    (13, "T: a : s0 : s0 : 1", "expected 2 actions (one per agent), '*' or a joint action index"),
    (13, "T: c 0 : s0 : s0 : 1", "unknown action of agent 1 'c'"),
    (13, "T: a 2 : s0 : s0 : 1", "action index 2 of agent 2 is out of range (agent 2 has 2 actions)"),
    (13, "T: 4 : s0 : s0 : 1", "joint action index 4 is out of range"),
    (13, "T: a 0 : s0 : s0 : 1 : 2", "expected 'T: <joint action> : <start state> : <end state> : <probability>'"),
    (13, "T: a 0 : s0 : s0 : lots", "expected a probability, got 'lots'"),
    (13, "Q: * :", "expected a 'T:', 'O:' or 'R:' entry"),
    (14, "0.5 0.5", "expected 2 lines of transition matrix rows"),  # matrix form, second row missing
    (17, "R: a 0 : s0 : * : * : nan", "a finite number"),
    (17, "R: a 0 : s0 : * : x z : 1", "unknown observation of agent 2 'z'"),
])
def test_malformed_snippets_name_line_and_expectation(line, text, expected):
    with pytest.raises(DpomdpSyntaxError) as err:
        parse_dpomdp(with_line(line, text))
    error_line = err.value.line
    assert expected in err.value.message, err.value.message
    # a missing matrix row is reported where the next entry starts
    assert error_line == (15 if line == 14 else line), (error_line, err.value.message)


def test_missing_agent_line_and_end_of_file():
    text = BASE.replace("a b\n2\nobservations:", "a b\nobservations:")
    with pytest.raises(DpomdpSyntaxError) as err:
        parse_dpomdp(text)
    assert err.value.line == 9 and "expected the actions of agent 2" in err.value.message
    with pytest.raises(DpomdpSyntaxError) as err:
        parse_dpomdp("agents: 2\ndiscount: 1\n")
    assert err.value.line == 3 and "unexpected end of file, expected 'values:'" in err.value.message
    with pytest.raises(DpomdpSyntaxError) as err:
        parse_dpomdp(BASE + "T: a 0 : s0 :\n")
    assert err.value.line == 19 and "expected a row of transition probabilities" in err.value.message


def test_probability_outside_unit_interval_names_its_line():
    with pytest.raises(DpomdpProbabilityError) as err:
        parse_dpomdp(BASE + "O: a 0 : s1 : x 0 : 1.5\n")
    assert err.value.line == 18 and "outside [0, 1]" in err.value.message


@pytest.mark.parametrize("extra, fragments, line", [
    ("T: a 0 : s0 : s1 : 0.3\n", ["transition probabilities for joint action (a 0)", "start state s0",
                                  "sum to 0.8", "last written on line 18"], 18),
    ("O: b 1 : s1 :\n0.7 0.2\n", ["observation probabilities for joint action (b 1)", "end state s1",
                                  "sum to 0.9"], 18),
    ("T: a 1 :\n1 0\n0.5 0.4\n", ["joint action (a 1)", "start state s1", "sum to 0.9"], 18),
])
def test_non_normalised_distributions_name_what_failed(extra, fragments, line):
    with pytest.raises(DpomdpProbabilityError) as err:
        parse_dpomdp(BASE + extra)
    for fragment in fragments:
        assert fragment in err.value.message, err.value.message
    assert err.value.line == line
    parse_dpomdp(BASE + extra, strict=False)  # syntax alone is fine


def test_sums_within_tolerance_are_accepted_and_start_is_checked():
    parse_dpomdp(BASE + "T: a 0 : s0 :\n0.5000004 0.4999999\n")
    with pytest.raises(DpomdpProbabilityError, match="start probabilities sum to 1.1"):
        parse_dpomdp(with_line(6, "0.5 0.6"))
    with pytest.raises(ProblemFileError):  # the common base class
        parse_dpomdp(with_line(6, "0.5 0.6"))


@pytest.mark.parametrize("start, expected", [
    ("start: s1", [0, 1]), ("start: 0", [1, 0]), ("start: 0.25 0.75", [0.25, 0.75]),
    ("start: uniform", [0.5, 0.5]), ("start include: s1", [0, 1]), ("start exclude: 1", [1, 0]),
    ("start include: 0 s1", [0.5, 0.5]),
])
def test_start_forms(start, expected):
    text = BASE.replace("start:\nuniform\n", start + "\n")
    np.testing.assert_allclose(parse_dpomdp(text).initial, expected)


@pytest.mark.parametrize("start", ["start: 2", "start include: s0 5"])
@pytest.mark.parametrize("strict", [True, False])
def test_start_state_out_of_range_is_an_error(start, strict):
    with pytest.raises(DpomdpSyntaxError) as err:
        parse_dpomdp(BASE.replace("start:\nuniform\n", start + "\n"), strict=strict)
    assert err.value.line == 5 and "state index" in err.value.message and "out of range" in err.value.message


def test_named_agents_wildcards_and_row_forms():
    text = BASE.replace("agents: 2", "agents: alice bob") + (
        "O: * 1 : * : * 0 : 0.5\n"
        "R: * : s1 : s0 :\n3 4\n"
        "R: b * : s0 :\n1 2\n5 6\n")
    m = parse_dpomdp(text)
    assert m.agent_names == ("alice", "bob")
    R = m.rewards
    np.testing.assert_allclose(R[:, 1, 0], [[3, 4]] * 4)
    np.testing.assert_allclose(R[m.joint_action((1, 0)), 0], [[1, 2], [5, 6]])
    np.testing.assert_allclose(R[m.joint_action((1, 1)), 0], [[1, 2], [5, 6]])
    assert R[m.joint_action((0, 0)), 0, 0, 0] == 1.5

"""The lifecycle manager's plans: which transitions each command sends, in what order."""

import itertools

from itrs_ros.nodes.lifecycle_plan import CannotPlan, COMMANDS, plan
import pytest

ORDER = ['/simulator', '/trainer', '/decision']
# rcl_lifecycle's default state machine, written out independently of the module:
# (state, transition label) -> the state it ends in on success.
MACHINE = {
    ('unconfigured', 'configure'): 'inactive', ('inactive', 'cleanup'): 'unconfigured',
    ('inactive', 'activate'): 'active', ('active', 'deactivate'): 'inactive',
    ('unconfigured', 'shutdown'): 'finalized', ('inactive', 'shutdown'): 'finalized',
    ('active', 'shutdown'): 'finalized',
}
STATES = ('unconfigured', 'inactive', 'active', 'finalized')


def _states(*labels):
    return dict(zip(ORDER, labels))


def test_startup_configures_every_node_before_it_activates_any():
    steps = plan('startup', _states('unconfigured', 'unconfigured', 'unconfigured'), ORDER)
    assert steps == [('/simulator', 'configure'), ('/trainer', 'configure'),
                     ('/decision', 'configure'), ('/simulator', 'activate'),
                     ('/trainer', 'activate'), ('/decision', 'activate')]


def test_only_the_transitions_a_node_still_needs_are_sent():
    assert plan('startup', _states('active', 'inactive', 'unconfigured'), ORDER) == [
        ('/decision', 'configure'), ('/trainer', 'activate'), ('/decision', 'activate')]
    assert plan('startup', _states('active', 'active', 'active'), ORDER) == []


def test_going_down_runs_against_the_bring_up_order():
    assert plan('pause', _states('active', 'active', 'active'), ORDER) == [
        ('/decision', 'deactivate'), ('/trainer', 'deactivate'), ('/simulator', 'deactivate')]
    assert plan('reset', _states('active', 'inactive', 'active'), ORDER) == [
        ('/decision', 'deactivate'), ('/simulator', 'deactivate'), ('/decision', 'cleanup'),
        ('/trainer', 'cleanup'), ('/simulator', 'cleanup')]
    assert plan('shutdown', _states('active', 'unconfigured', 'finalized'), ORDER) == [
        ('/simulator', 'deactivate'), ('/simulator', 'cleanup'), ('/trainer', 'shutdown'),
        ('/simulator', 'shutdown')]


def test_a_paused_graph_may_hold_nodes_never_configured():
    assert plan('pause', _states('active', 'unconfigured', 'inactive'), ORDER) == [
        ('/simulator', 'deactivate')]


@pytest.mark.parametrize('command, states, said', [
    ('resume', ('inactive', 'unconfigured', 'inactive'), '/trainer is unconfigured: use startup'),
    ('startup', ('active', 'finalized', 'unconfigured'), '/trainer is finalized: its process'),
    ('reset', ('finalized', 'active', 'active'), '/simulator is finalized'),
    ('startup', ('active', 'configuring', 'active'), "no primary state ('configuring')"),
    ('restart', ('active', 'active', 'active'), "unknown command 'restart'"),
])
def test_a_command_a_state_rules_out_is_refused_naming_the_node(command, states, said):
    with pytest.raises(CannotPlan, match=said.replace('(', r'\(').replace(')', r'\)')):
        plan(command, _states(*states), ORDER)


def _active_prefix(states):
    """Say whether the active nodes are the first ones of the order (none after another)."""
    flags = [states[n] == 'active' for n in ORDER]
    return flags == sorted(flags, reverse=True)


@pytest.mark.parametrize('command', COMMANDS)
def test_every_plan_is_valid_reaches_its_goal_and_keeps_the_callers_behind(command):
    goals = {'startup': {'active'}, 'pause': {'inactive', 'unconfigured'},
             'resume': {'active'}, 'reset': {'unconfigured'}, 'shutdown': {'finalized'}}
    planned = refused = 0
    for labels in itertools.product(STATES, repeat=len(ORDER)):
        states = _states(*labels)
        try:
            steps = plan(command, states, ORDER)
        except CannotPlan:
            refused += 1
            assert any(s == 'finalized' for s in labels) or (
                command == 'resume' and 'unconfigured' in labels)
            continue
        planned += 1
        ordered = _active_prefix(states)
        for node, transition in steps:
            assert (states[node], transition) in MACHINE, (labels, node, transition)
            states[node] = MACHINE[states[node], transition]
            if ordered:
                # no node is active while one it calls (earlier in the order) is not
                assert _active_prefix(states), (labels, steps)
        assert all(states[n] in goals[command] for n in ORDER), (labels, steps)
    assert planned and (refused or command == 'shutdown')

"""
Which lifecycle transitions a lifecycle manager's command sends, and in what order.

The managed nodes are listed in bring-up order (the simulators before the trainer that
calls them, the trainer before the decision node). Bringing up goes along that order
and taking down against it, so no node is active while one it calls is not. Startup
configures every node before it activates any: a node that cannot configure (a store
of another run, a missing file) stops the command before anything starts working.
"""

from __future__ import annotations

from typing import Mapping, Sequence

COMMANDS = ('startup', 'pause', 'resume', 'reset', 'shutdown')

# The primary states of rcl_lifecycle and where each transition leads.
PRIMARY_STATES = ('unconfigured', 'inactive', 'active', 'finalized')
LEADS_TO = {'configure': 'inactive', 'activate': 'active', 'deactivate': 'inactive',
            'cleanup': 'unconfigured', 'shutdown': 'finalized'}
STARTS_FROM = {'configure': ('unconfigured',), 'activate': ('inactive',),
               'deactivate': ('active',), 'cleanup': ('inactive',),
               'shutdown': ('unconfigured', 'inactive', 'active')}

# Each command as passes over the nodes: (transition, order), where the transition is
# sent to every node of the pass whose state it starts from.
PASSES = {
    'startup': (('configure', 1), ('activate', 1)),
    'pause': (('deactivate', -1),),
    'resume': (('activate', 1),),
    'reset': (('deactivate', -1), ('cleanup', -1)),
    'shutdown': (('deactivate', -1), ('cleanup', -1), ('shutdown', -1)),
}
# What every node is in once the command has run (a paused graph works nowhere: a node
# that was never configured is as paused as one deactivated).
GOAL = {'startup': ('active',), 'pause': ('inactive', 'unconfigured'), 'resume': ('active',),
        'reset': ('unconfigured',), 'shutdown': ('finalized',)}


class CannotPlan(ValueError):
    """The command cannot bring some node to its goal state from where it is."""


def plan(command: str, states: Mapping[str, str],
         order: Sequence[str]) -> list[tuple[str, str]]:
    """
    Return the (node, transition) pairs ``command`` sends, in the order it sends them.

    ``states`` holds each node's primary state. A node already in the goal state gets no
    transition. Raises CannotPlan, naming the node, when a state rules the command out:
    a finalized node (its process must be restarted), or resume on an unconfigured node.
    """
    if command not in PASSES:
        raise CannotPlan(f'unknown command {command!r}: one of {", ".join(COMMANDS)}')
    unknown = [n for n in order if states.get(n) not in PRIMARY_STATES]
    if unknown:
        raise CannotPlan(f'{unknown[0]} is in no primary state ({states.get(unknown[0])!r})')
    now = dict(states)
    steps = []
    for transition, direction in PASSES[command]:
        for node in order[::direction]:
            if now[node] in STARTS_FROM[transition]:
                steps.append((node, transition))
                now[node] = LEADS_TO[transition]
    stuck = [n for n in order if now[n] not in GOAL[command]]
    if stuck:
        node = stuck[0]
        hint = 'its process must be restarted' if now[node] == 'finalized' else 'use startup'
        raise CannotPlan(f'{node} is {states[node]}: {hint}')
    return steps

"""
Feed a recorded bag back as training data.

Its ``/itrs/outcomes`` messages become states and outcomes of an ITRS store. A bag is
imported once per store (its metadata hash is remembered), so running the import twice
adds nothing. No ROS imports.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from itrs_ros.core.simulator import Outcome
from itrs_ros.core.store import IMPORTED_NAMES, Store
from itrs_ros.tools.bag import outcomes


def bag_digest(path: str | Path) -> str:
    return hashlib.sha256((Path(path) / 'metadata.yaml').read_bytes()).hexdigest()[:16]


def action_names_of(records) -> dict[int, str]:
    """Return the action names a bag's outcomes give each action index (checked alike)."""
    names: dict[int, str] = {}
    for r in records:
        if not r.action_name:
            continue
        if names.setdefault(r.action, r.action_name) != r.action_name:
            raise ValueError(f'the bag names action {r.action} both {names[r.action]!r} and '
                             f'{r.action_name!r}: nothing imported')
    return names


def import_bag(bag: str | Path, store_path: str | Path) -> dict:
    """
    Add a bag's outcomes to the store at ``store_path``; return what was done.

    A (state, action) the store holds already is skipped: a bag recorded from this
    store's own training would otherwise count every run twice, and an import cut
    short is completed by running it again. A bag whose action names disagree with the
    store's (or with the names of an earlier import) is refused before anything is
    written: its action k would be stored as the store's action k.
    """
    digest = bag_digest(bag)
    records = outcomes(bag)
    names = action_names_of(records)
    with Store(store_path) as store:
        done = list(store.get_meta('imported_bags', []))
        if digest in done:
            return {'bag': str(bag), 'imported': 0, 'skipped': 'already imported'}
        known = dict(enumerate(store.get_meta('action_names') or []))
        known.update(store.imported_action_names())
        clash = {a: (n, known[a]) for a, n in names.items() if a in known and known[a] != n}
        if clash:
            said = ', '.join(f'{a}: {bag_name!r} in the bag, {store_name!r} in the store'
                             for a, (bag_name, store_name) in sorted(clash.items()))
            raise ValueError(f'action names differ ({said}): nothing imported')
        held = {(r.outcome.state_id, r.outcome.action) for r in store.outcomes()}
        added = 0
        for r in records:
            if (r.state_id, r.action) in held:
                continue
            store.add_state(r.state_id, r.features)
            store.add_outcome(Outcome(state_id=r.state_id, action=r.action, reward=r.reward,
                                      boxes_unloaded=r.boxes_unloaded,
                                      boxes_dropped=r.boxes_dropped,
                                      damage=r.damage, next_state_id=r.next_state_id,
                                      trailer_empty=r.trailer_empty, committed=r.committed),
                              kind='transition' if r.committed else 'selection')
            added += 1
        store.update_meta({'imported_bags': done + [digest],
                           IMPORTED_NAMES: {str(a): n for a, n in sorted({**known,
                                                                         **names}.items())}})
        return {'bag': str(bag), 'imported': added, 'already_held': len(records) - added}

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
from itrs_ros.core.store import Store
from itrs_ros.tools.bag import outcomes


def bag_digest(path: str | Path) -> str:
    return hashlib.sha256((Path(path) / 'metadata.yaml').read_bytes()).hexdigest()[:16]


def import_bag(bag: str | Path, store_path: str | Path) -> dict:
    digest = bag_digest(bag)
    with Store(store_path) as store:
        done = list(store.get_meta('imported_bags', []))
        if digest in done:
            return {'bag': str(bag), 'imported': 0, 'skipped': 'already imported'}
        records = outcomes(bag)
        added = 0
        for r in records:
            store.add_state(r.state_id, r.features)
            store.add_outcome(Outcome(state_id=r.state_id, action=r.action, reward=r.reward,
                                      boxes_unloaded=r.boxes_unloaded,
                                      boxes_dropped=r.boxes_dropped,
                                      damage=r.damage, next_state_id=r.next_state_id,
                                      trailer_empty=r.trailer_empty, committed=r.committed),
                              kind='transition' if r.committed else 'selection')
            added += 1
        store.set_meta('imported_bags', done + [digest])
        return {'bag': str(bag), 'imported': added}

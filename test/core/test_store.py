"""Tests of the durable outcome store."""

import math
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time

from itrs_ros.core.simulator import Outcome
from itrs_ros.core.store import SCHEMA_VERSION, SchemaVersionError, Store
import numpy as np
import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _outcome(state_id, action, reward, **kw):
    return Outcome(state_id=state_id, action=action, reward=reward, **kw)


def test_load_arrays_averages_runs_and_leaves_unobserved_nan(tmp_path):
    with Store(tmp_path / 'd.sqlite') as st:
        st.set_meta('n_actions', 3)
        st.add_state(10, [0.5, 1.0], episode=0, seed=3, grid_meta={'size': [2, 1, 1]})
        st.add_state(7, [0.25, 0.0])
        st.add_state(99, [1.0, 1.0])            # no outcome: not a training row
        st.add_outcome(_outcome(10, 0, 0.2), 'selection')
        st.add_outcome(_outcome(10, 0, 0.6), 'selection')
        st.add_outcome(_outcome(10, 2, 1.0, committed=True, next_state_id=7), 'transition')
        st.add_outcome(_outcome(7, 1, 0.3), 'selection')
        st.add_outcome(_outcome(7, 0, 0.9), 'oracle')
        ids, X, R = st.load_arrays()
        arrays = st.load_arrays()
    assert ids.tolist() == [10, 7]              # order of first observation
    np.testing.assert_allclose(X, [[0.5, 1.0], [0.25, 0.0]])
    assert R[0, 0] == pytest.approx(0.4) and R[0, 2] == 1.0 and math.isnan(R[0, 1])
    # The oracle run is evaluation data, never training data.
    assert math.isnan(R[1, 0]) and R[1, 1] == pytest.approx(0.3)
    assert arrays.counts.tolist() == [[2, 0, 1], [0, 1, 0]]
    assert len(arrays) == 3 and arrays[2] is arrays.R


def test_load_arrays_up_to_an_outcome_is_the_dataset_as_it_was_then(tmp_path):
    with Store(tmp_path / 'd.sqlite') as st:
        st.set_meta('n_actions', 2)
        st.add_state(1, [0.0])
        st.add_state(2, [1.0])
        assert st.last_outcome_id() == 0
        st.add_outcome(_outcome(1, 0, 0.2), 'selection')
        then = st.add_outcome(_outcome(1, 1, 0.4), 'selection')
        st.add_outcome(_outcome(2, 0, 0.9), 'oracle')          # not training data
        assert st.last_outcome_id() == then
        before = st.load_arrays()
        st.add_outcome(_outcome(1, 0, 0.6), 'selection')
        st.add_outcome(_outcome(2, 1, 0.8), 'selection')
        assert st.last_outcome_id() > then
        again = st.load_arrays(max_id=then)
        now = st.load_arrays()
    assert again.state_ids.tolist() == before.state_ids.tolist() == [1]
    np.testing.assert_array_equal(again.R, before.R)
    np.testing.assert_array_equal(again.counts, before.counts)
    assert now.state_ids.tolist() == [1, 2] and now.R[0, 0] == pytest.approx(0.4)


def test_outcome_fields_round_trip(tmp_path):
    o = Outcome(state_id=4, action=1, reward=0.75, boxes_unloaded=3, boxes_dropped=1,
                damage=0.5, next_state_id=5, trailer_empty=True, committed=True,
                wall_seconds=12.5)
    with Store(tmp_path / 'd.sqlite') as st:
        st.add_state(4, [1.0])
        oid = st.add_outcome(o, 'transition')
        [row] = st.outcomes(state_id=4)
    assert row.id == oid and row.kind == 'transition' and row.outcome == o


def test_rejects_bad_outcomes_and_states(tmp_path):
    with Store(tmp_path / 'd.sqlite') as st:
        st.add_state(1, [0.0, 1.0])
        with pytest.raises(ValueError, match='kind'):
            st.add_outcome(_outcome(1, 0, 0.5), 'guess')
        with pytest.raises(ValueError, match='reward'):
            st.add_outcome(_outcome(1, 0, 1.5), 'selection')
        with pytest.raises(ValueError, match='state_id 2'):
            st.add_outcome(_outcome(2, 0, 0.5), 'selection')
        with pytest.raises(ValueError, match='state_id 1'):
            st.add_state(1, [1.0, 1.0])
        assert st.add_state(1, [0.0, 1.0]) is False     # same features: fine
        assert st.count_outcomes() == 0


def test_meta_round_trips_and_none_deletes(tmp_path):
    path = tmp_path / 'd.sqlite'
    with Store(path) as st:
        st.update_meta({'t': 5, 'config': {'epsilon': 0.35}})
        st.set_meta('t', 6)
    with Store(path) as st:
        assert st.get_meta('t') == 6 and st.meta() == {'t': 6, 'config': {'epsilon': 0.35}}
        st.set_meta('t', None)
        assert st.get_meta('t', 'gone') == 'gone'


def test_unknown_schema_version_raises(tmp_path):
    path = tmp_path / 'd.sqlite'
    Store(path).close()
    db = sqlite3.connect(path)
    assert db.execute('PRAGMA user_version').fetchone()[0] == SCHEMA_VERSION
    db.execute('PRAGMA user_version = 99')
    db.commit()
    db.close()
    with pytest.raises(SchemaVersionError, match='version 99'):
        Store(path)


def test_foreign_database_is_refused(tmp_path):
    path = tmp_path / 'other.sqlite'
    db = sqlite3.connect(path)
    db.execute('CREATE TABLE t (x)')
    db.commit()
    db.close()
    with pytest.raises(SchemaVersionError):
        Store(path)


def test_reader_in_another_process_sees_committed_rows(tmp_path):
    path = tmp_path / 'd.sqlite'
    with Store(path) as st:
        st.add_state(1, [0.5])
        st.add_outcome(_outcome(1, 0, 0.5), 'selection')
        code = ('from itrs_ros.core.store import Store\n'
                f'st = Store({str(path)!r}, readonly=True)\n'
                'print(st.count_outcomes(), st.load_arrays().R.tolist())\n')
        out = subprocess.run([sys.executable, '-c', code], cwd=REPO, capture_output=True,
                             text=True, timeout=60, check=True).stdout.split(None, 1)
    assert out[0] == '1' and out[1].strip() == '[[0.5]]'


_FILLER = textwrap.dedent("""
    import resource, sqlite3, sys
    from itrs_ros.core.simulator import Outcome
    from itrs_ros.core.store import Store
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (256 * 1024, hard))
    st = Store(sys.argv[1])
    i = 0
    try:
        while True:
            st.add_state(i, [i * 0.5, 1.0])
            st.add_outcome(Outcome(state_id=i, action=0, reward=0.5), 'selection',
                           meta={'written': i + 1})
            i += 1
    except sqlite3.Error as exc:
        failed = repr(exc)
    resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))       # room again
    st.add_state(i, [i * 0.5, 1.0])
    st.add_outcome(Outcome(state_id=i, action=0, reward=0.5), 'selection',
                   meta={'written': i + 1})
    print(i, st.count_outcomes(), st.get_meta('written'), failed)
""")


def test_a_write_the_disk_refuses_leaves_the_store_as_it_was_and_usable(tmp_path):
    """A real failure: the writer's file size limit (RLIMIT_FSIZE) is 256 KB."""
    out = subprocess.run([sys.executable, '-c', _FILLER, str(tmp_path / 'd.sqlite')], cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    written, count, meta, failed = out.stdout.split(None, 3)
    # every outcome acknowledged before the failure is there, the failed one is not,
    # and the next write after it is stored with its meta
    assert int(count) == int(written) + 1 and int(meta) == int(written) + 1, out.stdout
    assert 'Error' in failed and int(written) > 0, out.stdout
    with Store(tmp_path / 'd.sqlite', readonly=True) as st:
        assert st.count_outcomes() == int(count)


_WRITER = textwrap.dedent("""
    import sys
    from itrs_ros.core.simulator import Outcome
    from itrs_ros.core.store import Store
    st = Store(sys.argv[1])
    i = st.get_meta('written', 0)
    while True:
        st.add_state(i, [i * 0.5, 1.0])
        oid = st.add_outcome(Outcome(state_id=i, action=i % 3, reward=(i % 10) / 10),
                             'selection', meta={'written': i + 1})
        print(oid, i, flush=True)
        i += 1
""")


def test_store_survives_sigkill_of_the_writer(tmp_path):
    path = tmp_path / 'd.sqlite'
    acked = {}
    for _ in range(2):          # kill, reopen, kill again: resume keeps going
        child = subprocess.Popen([sys.executable, '-c', _WRITER, str(path)], cwd=REPO,
                                 stdout=subprocess.PIPE, text=True)
        lines = []
        deadline = time.monotonic() + 60
        while len(lines) < 40 and time.monotonic() < deadline:
            line = child.stdout.readline()
            if not line:
                break
            lines.append(line)
        os.kill(child.pid, signal.SIGKILL)       # mid-run: it is writing the next row
        rest = child.stdout.read()
        child.wait(timeout=30)
        assert child.returncode == -signal.SIGKILL
        for line in lines + rest.splitlines(keepends=True):
            if line.endswith('\n'):               # a complete line = an acknowledged id
                oid, i = map(int, line.split())
                acked[oid] = i
    assert len(acked) >= 80
    with Store(path) as st:
        stored = {r.id: r.outcome for r in st.outcomes()}
        for oid, i in acked.items():
            assert oid in stored, f'acknowledged outcome {oid} lost'
            assert stored[oid].state_id == i and stored[oid].reward == (i % 10) / 10
        # Resume: the counter in meta agrees with the rows on disk (written together).
        assert st.get_meta('written') == len(stored)
        # A kill between add_state and add_outcome leaves one state without outcome.
        assert st.n_states() in (len(stored), len(stored) + 1)
        assert sorted(r.outcome.state_id for r in st.outcomes()) == list(range(len(stored)))

"""bench/make_standard_dataset.py: a small run, and resuming an interrupted one."""

import json
from pathlib import Path
import subprocess
import sys

from itrs_ros.core.store import Store
import numpy as np
import pytest
from sim_bridge.replay import OracleTable, ReplaySimulator

ROOT = Path(__file__).resolve().parents[2]
ARGS = ['--boxes', '20-30', '--max-steps', '3', '--workers', '2', '--actions', 'pick,sweep']


def run(out: Path, trailers: int, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-m', 'bench.make_standard_dataset',
                           '--out', str(out), '--trailers', str(trailers), *ARGS, *extra],
                          capture_output=True, text=True, timeout=200, cwd=ROOT)


def make(out: Path, trailers: int, *extra: str) -> subprocess.CompletedProcess:
    res = run(out, trailers, *extra)
    assert res.returncode == 0, res.stderr
    return res


def load(path: Path) -> OracleTable:
    with Store(path, readonly=True) as st:
        return OracleTable.from_store(st)


def test_small_dataset_is_a_replayable_oracle_table(tmp_path):
    out = tmp_path / 'std.sqlite'
    res = make(out, 2)
    assert 'trailers 2/2' in res.stderr
    t = load(out)
    assert t.action_names == ('pick', 'sweep')
    assert [len(e) for e in t.episodes()] == [4, 4]           # 3 states + the terminal one
    assert sorted(t.seed[[e[0] for e in t.episodes()]].tolist()) == [0, 1]
    body = ~t.is_last()
    assert not np.isnan(t.reward[body]).any() and np.isnan(t.reward[~body]).all()
    info = json.loads(subprocess.run(
        [sys.executable, '-m', 'bench.make_standard_dataset', '--describe', str(out)],
        capture_output=True, text=True, timeout=120, check=True, cwd=ROOT).stdout)
    assert info['trailers'] == info['finished_trailers'] == 2 and info['states'] == 8
    assert info['complete_states'] == 6 and info['outcomes'] == 12
    assert sum(
        info['only_best_share'].values()) == pytest.approx(1 - info['tied_states_share'], abs=2e-3)
    assert min(info['best_share'].values()) >= 0 and sum(info['best_share'].values()) >= 1 - 1e-9
    rep = ReplaySimulator(t, seed=1)
    while not rep.done:
        rep.simulate(rep.state_id, 0, commit=True)
    # Resuming a finished dataset does nothing; a longer one adds only the new trailer.
    assert 'to do' in make(out, 2).stderr and load(out).n_states == t.n_states
    make(out, 3)
    t3 = load(out)
    assert t3.n_states == t.n_states + 4 and set(t3.seed.tolist()) == {0, 1, 2}


def test_resume_within_a_trailer_gives_the_same_table(tmp_path):
    clean = tmp_path / 'clean.sqlite'
    make(clean, 1)
    full = load(clean)
    # An interrupted run: the first state complete, the second with only its committed
    # outcome (the script writes that one first), nothing after.
    part = tmp_path / 'part.sqlite'
    keep = 2
    cut = OracleTable(
        action_names=full.action_names, state_ids=full.state_ids[:keep],
        features=full.features[:keep], episode=full.episode[:keep], seed=full.seed[:keep],
        committed_action=np.append(full.committed_action[:keep - 1], -1),
        reward=full.reward[:keep], boxes_unloaded=full.boxes_unloaded[:keep],
        boxes_dropped=full.boxes_dropped[:keep], damage=full.damage[:keep],
        next_state_id=full.next_state_id[:keep], trailer_empty=full.trailer_empty[:keep])
    with Store(part) as st:
        cut.to_store(st)
        a = int(full.committed_action[1])
        st.add_outcome(full.outcome(1, a, committed=True, next_id=int(full.state_ids[2])),
                       'oracle')
        n_before = st.count_outcomes('oracle')
    res = make(part, 1)
    assert '1 states already complete' in res.stderr
    resumed = load(part)
    with Store(part, readonly=True) as st:
        # No outcome written twice: 2 actions on each of the 3 non-terminal states.
        assert st.count_outcomes('oracle') == 2 * 3 and n_before == 3
    for name in ('state_ids', 'features', 'committed_action', 'reward', 'boxes_unloaded',
                 'boxes_dropped', 'damage'):
        np.testing.assert_array_equal(getattr(resumed, name), getattr(full, name), err_msg=name)


def test_trailer_settings_are_part_of_the_dataset_and_checked(tmp_path):
    out = tmp_path / 'std.sqlite'
    make(out, 1)
    with Store(out, readonly=True) as st:
        shape = st.get_meta('dataset')
    # The standard trailers: a collapsed front, recorded in the table's settings.
    assert shape['fallen'] == {'fallen_fraction_max': 0.2, 'fallen_max': 24,
                               'fallen_zone': 1.6, 'fallen_stacked': 0.3}
    refused = run(out, 1, '--fallen-stacked', '0')
    assert refused.returncode != 0 and 'was recorded with' in refused.stderr
    bad = run(tmp_path / 'bad.sqlite', 1, '--fallen-zone', 'nan')
    assert bad.returncode != 0 and 'fallen_zone' in bad.stderr
    assert not (tmp_path / 'bad.sqlite').exists()


def test_sigterm_stops_the_workers_and_the_table_resumes(tmp_path):
    import os
    import signal
    import time
    out = tmp_path / 'std.sqlite'
    cmd = [sys.executable, '-m', 'bench.make_standard_dataset', '--out', str(out),
           '--trailers', '2', '--boxes', '60-80', '--max-steps', '12', '--workers', '2',
           '--actions', 'pick,sweep']
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    lines = []
    for line in proc.stderr:    # progress lines come every 10 s; the first after one state
        lines.append(line)
        if 'states' in line and 'runs' in line and ' states 0 ' not in line:
            break
    workers = [int(p) for p in subprocess.run(['pgrep', '-P', str(proc.pid)], capture_output=True,
                                              text=True).stdout.split()]
    assert workers, ''.join(lines)
    proc.send_signal(signal.SIGTERM)
    rest = proc.stderr.read()
    assert proc.wait(timeout=60) == 130, rest
    assert 'the same command resumes' in rest
    deadline = time.time() + 20
    while time.time() < deadline and any(os.path.exists(f'/proc/{w}') for w in workers):
        time.sleep(0.2)
    assert not any(os.path.exists(f'/proc/{w}') for w in workers), 'a worker outlived the recorder'
    before = load(out).n_states
    resumed = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert resumed.returncode == 0 and 'trailers 2/2' in resumed.stderr, resumed.stderr
    assert 0 < before < load(out).n_states

"""
The durable dataset D of ITRS: every simulator outcome, in SQLite.

A simulator run costs minutes, so none may be lost: ``add_outcome`` commits (WAL
journal, ``synchronous=FULL``) before it returns, and a process killed at any point
leaves every acknowledged outcome on disk. One writer process at a time; readers in
other processes see committed data (WAL lets them read while the writer writes).

Tables (schema version :data:`SCHEMA_VERSION`, kept in ``PRAGMA user_version``):

- ``states``: one row per observed state: the feature vector x = Phi(v) as a float32
  blob, and optional episode, seed and grid metadata (JSON).
- ``outcomes``: one row per simulator run: the fields of
  :class:`itrs_ros.core.simulator.Outcome` plus ``kind`` ('selection' = a candidate action
  tried by SelectActions or a baseline, 'transition' = the commit of an action not yet
  tried on that state, 'oracle' = evaluation data kept out of training) and the time.
- ``meta``: JSON values by key (the loop's iteration counter, current state, config),
  so a restarted trainer continues where it stopped.

No ROS imports.
"""

from __future__ import annotations

from dataclasses import dataclass
import json
import math
import os
import sqlite3
import time
from typing import Any, Iterable, Mapping, Sequence

from itrs_ros.core.simulator import Outcome
import numpy as np

SCHEMA_VERSION = 1
KINDS = ('selection', 'transition', 'oracle')
TRAINING_KINDS = ('selection', 'transition')

_SCHEMA = """
CREATE TABLE states (
    seq        INTEGER PRIMARY KEY AUTOINCREMENT,  -- insertion order
    state_id   INTEGER NOT NULL UNIQUE,
    dim        INTEGER NOT NULL,
    features   BLOB NOT NULL,                      -- float32, little-endian, dim values
    episode    INTEGER,
    seed       INTEGER,
    grid_meta  TEXT,                               -- JSON or NULL
    created    REAL NOT NULL                       -- unix time, s
);
CREATE TABLE outcomes (
    id             INTEGER PRIMARY KEY AUTOINCREMENT,
    state_id       INTEGER NOT NULL REFERENCES states(state_id),
    action         INTEGER NOT NULL CHECK (action >= 0),
    reward         REAL NOT NULL CHECK (reward >= 0.0 AND reward <= 1.0),
    boxes_unloaded INTEGER NOT NULL,
    boxes_dropped  INTEGER NOT NULL,
    damage         REAL NOT NULL,
    next_state_id  INTEGER NOT NULL,
    trailer_empty  INTEGER NOT NULL,
    committed      INTEGER NOT NULL,
    wall_seconds   REAL NOT NULL,
    kind           TEXT NOT NULL CHECK (kind IN ('selection', 'transition', 'oracle')),
    created        REAL NOT NULL
);
CREATE INDEX outcomes_state ON outcomes(state_id, action);
CREATE TABLE meta (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL                            -- JSON
);
"""


class SchemaVersionError(RuntimeError):
    """The file is not a store this code can read (unknown schema version)."""


def _kind_condition(kinds: Sequence[str], prefix: str = '',
                    max_id: int | None = None) -> tuple[str, list]:
    """Return an outcomes WHERE condition on kind (and id <= max_id) with its arguments."""
    sql = f'{prefix}kind IN ({",".join("?" * len(kinds))})'
    args: list = list(kinds)
    if max_id is not None:
        sql += f' AND {prefix}id <= ?'
        args.append(int(max_id))
    return sql, args


@dataclass(frozen=True)
class StoredOutcome:
    """An outcome row as read back from the store."""

    id: int  # noqa: A003 (the row id column of the outcomes table)
    kind: str
    created: float
    outcome: Outcome


@dataclass(frozen=True)
class Arrays:
    """The dataset as arrays: one row per state with at least one outcome."""

    state_ids: np.ndarray     # (N,) int64, in order of first observation
    X: np.ndarray             # (N, d) float64 features
    R: np.ndarray             # (N, n) mean reward per state and action, nan if unobserved
    counts: np.ndarray        # (N, n) number of runs behind every R entry

    # Behaves as the 3-tuple (state_ids, X, R): ``ids, X, R = store.load_arrays()``.
    def __iter__(self):
        return iter((self.state_ids, self.X, self.R))

    def __getitem__(self, i):
        return (self.state_ids, self.X, self.R)[i]

    def __len__(self) -> int:
        return 3


def _json(value: Any) -> str:
    return json.dumps(value, sort_keys=True, allow_nan=False)


# meta key: action index -> name, as the bags imported into the store named them
IMPORTED_NAMES = 'imported_action_names'


class Store:
    """The ITRS dataset in one SQLite file. Use as a context manager or call close()."""

    def __init__(self, path: str | os.PathLike, readonly: bool = False,
                 timeout: float = 30.0) -> None:
        self.path = os.fspath(path)
        self.readonly = readonly
        if readonly:
            if not os.path.exists(self.path):
                raise FileNotFoundError(f'path {self.path!r}: no such store')
            uri = 'file:' + os.path.abspath(self.path) + '?mode=ro'
            self._db = sqlite3.connect(uri, uri=True, timeout=timeout,
                                       isolation_level=None, check_same_thread=False)
        else:
            self._db = sqlite3.connect(self.path, timeout=timeout, isolation_level=None,
                                       check_same_thread=False)
        try:
            self._db.execute(f'PRAGMA busy_timeout = {int(timeout * 1000)}')
            if not readonly:
                mode = self._db.execute('PRAGMA journal_mode = WAL').fetchone()[0]
                if mode.lower() != 'wal':
                    raise RuntimeError(f'path {self.path!r}: cannot use WAL journal ({mode})')
            self._db.execute('PRAGMA synchronous = FULL')
            self._db.execute('PRAGMA foreign_keys = ON')
            self._open_schema()
        except BaseException:
            self._db.close()
            raise

    # -- schema ---------------------------------------------------------------------

    def _open_schema(self) -> None:
        version = self._db.execute('PRAGMA user_version').fetchone()[0]
        tables = {r[0] for r in self._db.execute(
            "SELECT name FROM sqlite_master WHERE type = 'table'")}
        if version == 0 and not tables - {'sqlite_sequence'}:
            if self.readonly:
                raise SchemaVersionError(f'path {self.path!r}: empty file, not a store')
            with self._transaction():
                for stmt in _SCHEMA.split(';'):
                    if stmt.strip():
                        self._db.execute(stmt)
                self._db.execute(f'PRAGMA user_version = {SCHEMA_VERSION}')
            return
        if version != SCHEMA_VERSION:
            raise SchemaVersionError(
                f'path {self.path!r}: store schema version {version}, this code reads '
                f'version {SCHEMA_VERSION}')
        missing = {'states', 'outcomes', 'meta'} - tables
        if missing:
            raise SchemaVersionError(f'path {self.path!r}: tables {sorted(missing)} missing')

    class _Txn:

        def __init__(self, db: sqlite3.Connection) -> None:
            self.db = db

        def __enter__(self):
            # IMMEDIATE takes the write lock up front, so a second writer waits (busy
            # timeout) instead of failing half-way.
            self.db.execute('BEGIN IMMEDIATE')
            return self.db

        def __exit__(self, exc_type, exc, tb):
            if exc_type is None:
                try:
                    self.db.execute('COMMIT')
                except sqlite3.Error:
                    # A full disk or an I/O error may or may not have rolled the
                    # transaction back (SQLite's "Response To Errors Within A Transaction"
                    # asks for an explicit ROLLBACK): nothing of it is kept, and the
                    # connection is ready for the next one.
                    self._rollback()
                    raise
            else:
                self._rollback()
            return False

        def _rollback(self) -> None:
            if self.db.in_transaction:
                self.db.execute('ROLLBACK')

    def _transaction(self) -> 'Store._Txn':
        if self.readonly:
            raise PermissionError(f'path {self.path!r}: store opened read-only')
        return Store._Txn(self._db)

    @property
    def schema_version(self) -> int:
        return int(self._db.execute('PRAGMA user_version').fetchone()[0])

    # -- writing --------------------------------------------------------------------

    def add_state(self, state_id: int, features: Sequence[float] | np.ndarray,
                  episode: int | None = None, seed: int | None = None,
                  grid_meta: Mapping[str, Any] | None = None) -> bool:
        """
        Record a state's features; True if new, False if already there with the same ones.

        A state id seen before with different features raises ``ValueError``: outcomes
        are keyed by state id, so mixing two states under one id would corrupt R.
        """
        x = np.ascontiguousarray(np.asarray(features, dtype='<f4').ravel())
        if not np.all(np.isfinite(x)):
            raise ValueError(f'features of state_id {state_id} must be finite')
        with self._transaction() as db:
            row = db.execute('SELECT features FROM states WHERE state_id = ?',
                             (int(state_id),)).fetchone()
            if row is not None:
                if bytes(row[0]) != x.tobytes():
                    raise ValueError(
                        f'state_id {state_id} is already stored with different features')
                return False
            db.execute(
                'INSERT INTO states (state_id, dim, features, episode, seed, grid_meta, '
                'created) VALUES (?, ?, ?, ?, ?, ?, ?)',
                (int(state_id), int(x.size), x.tobytes(),
                 None if episode is None else int(episode),
                 None if seed is None else int(seed),
                 None if grid_meta is None else _json(dict(grid_meta)), time.time()))
        return True

    def add_outcome(self, outcome: Outcome, kind: str,
                    meta: Mapping[str, Any] | None = None) -> int:
        """
        Append one simulator run; returns its row id once it is committed to disk.

        ``meta`` items are written in the same transaction, so the loop's progress and
        the outcome it depends on are saved together or not at all.
        """
        if kind not in KINDS:
            raise ValueError(f'kind must be one of {KINDS}, got {kind!r}')
        r = float(outcome.reward)
        if not (0.0 <= r <= 1.0):
            raise ValueError(f'outcome.reward must be in [0, 1], got {r!r}')
        if int(outcome.action) < 0:
            raise ValueError(f'outcome.action must be >= 0, got {outcome.action!r}')
        with self._transaction() as db:
            try:
                cur = db.execute(
                    'INSERT INTO outcomes (state_id, action, reward, boxes_unloaded, '
                    'boxes_dropped, damage, next_state_id, trailer_empty, committed, '
                    'wall_seconds, kind, created) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)',
                    (int(outcome.state_id), int(outcome.action), r,
                     int(outcome.boxes_unloaded), int(outcome.boxes_dropped),
                     float(outcome.damage), int(outcome.next_state_id),
                     int(bool(outcome.trailer_empty)), int(bool(outcome.committed)),
                     float(outcome.wall_seconds), kind, time.time()))
            except sqlite3.IntegrityError as exc:
                raise ValueError(
                    f'outcome.state_id {outcome.state_id}: add_state first ({exc})') from None
            if meta:
                self._put_meta(db, meta)
            return int(cur.lastrowid)

    def set_meta(self, key: str, value: Any) -> None:
        """Store a JSON-serialisable value under ``key`` (committed on return)."""
        self.update_meta({key: value})

    def update_meta(self, items: Mapping[str, Any]) -> None:
        """Store several meta values in one transaction."""
        with self._transaction() as db:
            self._put_meta(db, items)

    @staticmethod
    def _put_meta(db: sqlite3.Connection, items: Mapping[str, Any]) -> None:
        for key, value in items.items():
            if not isinstance(key, str):
                raise ValueError(f'meta key must be a string, got {key!r}')
            if value is None:
                db.execute('DELETE FROM meta WHERE key = ?', (key,))
            else:
                db.execute('INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)',
                           (key, _json(value)))

    # -- reading --------------------------------------------------------------------

    def get_meta(self, key: str, default: Any = None) -> Any:
        row = self._db.execute('SELECT value FROM meta WHERE key = ?', (key,)).fetchone()
        return default if row is None else json.loads(row[0])

    def imported_action_names(self) -> dict[int, str]:
        """Return the action names the imported bags gave each action index (import-bag)."""
        return {int(a): n for a, n in (self.get_meta(IMPORTED_NAMES) or {}).items()}

    def meta(self) -> dict[str, Any]:
        return {k: json.loads(v) for k, v in self._db.execute('SELECT key, value FROM meta')}

    def n_states(self) -> int:
        return int(self._db.execute('SELECT COUNT(*) FROM states').fetchone()[0])

    def count_outcomes(self, kind: str | Iterable[str] | None = None) -> int:
        kinds = self._kinds(kind)
        q = 'SELECT COUNT(*) FROM outcomes'
        if kinds is None:
            return int(self._db.execute(q).fetchone()[0])
        where, args = _kind_condition(kinds)
        return int(self._db.execute(f'{q} WHERE {where}', args).fetchone()[0])

    @staticmethod
    def _kinds(kind: str | Iterable[str] | None) -> tuple[str, ...] | None:
        if kind is None:
            return None
        kinds = (kind,) if isinstance(kind, str) else tuple(kind)
        for k in kinds:
            if k not in KINDS:
                raise ValueError(f'kind must be among {KINDS}, got {k!r}')
        return kinds

    def has_state(self, state_id: int) -> bool:
        return self._db.execute('SELECT 1 FROM states WHERE state_id = ?',
                                (int(state_id),)).fetchone() is not None

    def features(self, state_id: int) -> np.ndarray:
        row = self._db.execute('SELECT features FROM states WHERE state_id = ?',
                               (int(state_id),)).fetchone()
        if row is None:
            raise KeyError(f'state_id {state_id} not in store')
        return np.frombuffer(row[0], dtype='<f4').astype(float)

    def outcomes(self, state_id: int | None = None,
                 kind: str | Iterable[str] | None = None) -> list[StoredOutcome]:
        """Outcome rows in insertion order, optionally of one state and/or kinds."""
        q = ('SELECT id, kind, created, state_id, action, reward, boxes_unloaded, '
             'boxes_dropped, damage, next_state_id, trailer_empty, committed, wall_seconds '
             'FROM outcomes')
        where, args = [], []
        if state_id is not None:
            where.append('state_id = ?')
            args.append(int(state_id))
        kinds = self._kinds(kind)
        if kinds is not None:
            cond, cond_args = _kind_condition(kinds)
            where.append(cond)
            args.extend(cond_args)
        if where:
            q += ' WHERE ' + ' AND '.join(where)
        q += ' ORDER BY id'
        out = []
        for row in self._db.execute(q, args):
            out.append(StoredOutcome(
                id=row[0], kind=row[1], created=row[2],
                outcome=Outcome(state_id=row[3], action=row[4], reward=row[5],
                                boxes_unloaded=row[6], boxes_dropped=row[7], damage=row[8],
                                next_state_id=row[9], trailer_empty=bool(row[10]),
                                committed=bool(row[11]), wall_seconds=row[12])))
        return out

    def last_outcome_id(self, kinds: Sequence[str] = TRAINING_KINDS) -> int:
        """Return the id of the newest outcome of ``kinds`` (0 if none)."""
        where, args = _kind_condition(self._kinds(tuple(kinds)))
        row = self._db.execute(f'SELECT MAX(id) FROM outcomes WHERE {where}', args).fetchone()
        return int(row[0] or 0)

    def load_arrays(self, n_actions: int | None = None,
                    kinds: Sequence[str] = TRAINING_KINDS,
                    max_id: int | None = None) -> Arrays:
        """
        Load the dataset as (state_ids, X, R).

        R[s, a] is the mean reward of the runs of a on s (nan if none). Only states with
        an outcome of ``kinds`` appear; oracle rows are left out by default, so
        evaluation data never leaks into training. With ``max_id``, only the outcomes
        up to that id: the dataset as it was when that outcome was the newest.

        ``n_actions`` defaults to the meta value 'n_actions', else max action + 1.
        """
        kinds_t = self._kinds(tuple(kinds))
        if n_actions is None:
            n_actions = self.get_meta('n_actions')
        where, args = _kind_condition(kinds_t, 'o.', max_id)
        # One consistent snapshot for both queries (a writer may be appending).
        self._db.execute('BEGIN')
        try:
            agg = self._db.execute(
                f'SELECT s.seq, o.state_id, o.action, SUM(o.reward), COUNT(*) '
                f'FROM outcomes o JOIN states s ON s.state_id = o.state_id '
                f'WHERE {where} GROUP BY o.state_id, o.action ORDER BY s.seq',
                args).fetchall()
            seqs = sorted({r[0] for r in agg})
            feats = {}
            if seqs:
                for seq, blob in self._db.execute(
                        'SELECT seq, features FROM states WHERE seq IN (SELECT DISTINCT s.seq '
                        'FROM outcomes o JOIN states s ON s.state_id = o.state_id '
                        f'WHERE {where})', args):
                    feats[seq] = blob
        finally:
            self._db.execute('COMMIT')
        max_action = max((r[2] for r in agg), default=-1)
        n = int(n_actions) if n_actions is not None else max_action + 1
        if max_action >= n:
            raise ValueError(f'n_actions {n} but the store holds action {max_action}')
        row_of = {seq: i for i, seq in enumerate(seqs)}
        N = len(seqs)
        dims = {len(feats[s]) // 4 for s in seqs}
        if len(dims) > 1:
            raise ValueError(f'states have different feature widths {sorted(dims)}')
        d = dims.pop() if dims else 0
        X = np.empty((N, d), dtype=float)
        for seq, i in row_of.items():
            X[i] = np.frombuffer(feats[seq], dtype='<f4')
        sums = np.zeros((N, n))
        counts = np.zeros((N, n), dtype=np.int64)
        state_ids = np.empty(N, dtype=np.int64)
        for seq, sid, a, s, c in agg:
            i = row_of[seq]
            state_ids[i] = sid
            sums[i, a] = s
            counts[i, a] = c
        with np.errstate(invalid='ignore', divide='ignore'):
            R = np.where(counts > 0, sums / np.maximum(counts, 1), math.nan)
        return Arrays(state_ids=state_ids, X=X, R=R, counts=counts)

    # -- lifetime -------------------------------------------------------------------

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> 'Store':
        return self

    def __exit__(self, *exc) -> None:
        self.close()

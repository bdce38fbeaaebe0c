"""Group commit for `POST /labels`: the labels that arrive together share one transaction.

Each label still runs its own checks and statements, inside a savepoint of its own, so one bad
label never takes the others down; but the batch ends in one COMMIT, one fsync, before any of
its requests is answered. Under load the batch grows by itself (everything that queued while
the previous commit was on disk), so the cost of durability is paid once per batch instead of
once per label, and an idle service still commits each label at once.

The common case (a fresh label for a query the caller holds, or may take) runs as six plain
DB-API statements on one connection of the writer thread. Anything else (a retry, a second
label, a lease held elsewhere, a finished or withdrawn query) is rolled back to its savepoint
and decided after the commit by `labels.submit_label`, the reference implementation of the rules.
"""

from __future__ import annotations

import asyncio
import logging
import queue
import threading
from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import Engine
from sqlmodel import Session

from cbrlhf.labeling import db, labels, schemas
from cbrlhf.labeling.acceptance import LeaseView, label_refusal
from cbrlhf.labeling.errors import ServiceError
from cbrlhf.labeling.models import utcnow
from cbrlhf.labeling.principal import Principal

log = logging.getLogger("cbrlhf.labeling")

MAX_BATCH = 512
UNAVAILABLE = "the database is unavailable; retry in a few seconds (the same submission_id is safe)"


@dataclass
class _Pending:
    who: Principal
    body: schemas.LabelCreate
    loop: asyncio.AbstractEventLoop
    future: asyncio.Future


class _Fallback(Exception):
    """This label leaves the fast path: labels.submit_label decides it after the commit."""


class LabelWriter:
    def __init__(self, engine: Engine):
        self.engine = engine
        self.sqlite = engine.dialect.name == "sqlite"
        self.integrity_error = engine.dialect.dbapi.IntegrityError
        self._queue: queue.SimpleQueue[_Pending | None] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._conn = None
        self._sql = {name: stmt if self.sqlite else stmt.replace("?", "%s")
                     for name, stmt in _STATEMENTS.items()}
        if not self.sqlite:
            self._sql["query"] += " FOR UPDATE"  # SQLite's BEGIN IMMEDIATE already serialises

    # ------------------------------------------------------------------ the request side
    async def submit(self, who: Principal, body: schemas.LabelCreate
                     ) -> tuple[schemas.LabelPublic | dict, bool]:
        """(label, created), once the label's transaction is on disk."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="label-writer", daemon=True)
            self._thread.start()
        loop = asyncio.get_running_loop()
        future = loop.create_future()
        self._queue.put(_Pending(who, body, loop, future))
        return await future

    def close(self) -> None:
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join(timeout=10)
            self._thread = None

    # ------------------------------------------------------------------ the writer thread
    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                break
            batch = [item]
            while len(batch) < MAX_BATCH:
                try:
                    more = self._queue.get_nowait()
                except queue.Empty:
                    break
                if more is None:
                    self._queue.put(None)  # finish this batch, then stop
                    break
                batch.append(more)
            answers: dict[asyncio.AbstractEventLoop, list] = {}
            for pending, result in zip(batch, self._write(batch)):
                if isinstance(result, _Fallback):
                    result = self._decide_slowly(pending)
                answers.setdefault(pending.loop, []).append((pending.future, result))
            # one wake-up of each event loop for the whole batch, not one per label
            for loop, done in answers.items():
                loop.call_soon_threadsafe(_resolve_all, done)
        if self._conn is not None:
            self._conn.close()

    def _write(self, batch: list[_Pending]) -> list:
        """One transaction for the batch; per label a result, an exception or a _Fallback."""
        try:
            conn = self._connection()
            cur = conn.cursor()
            lock = db.sqlite_write_lock(self.engine) if self.sqlite else None
            if lock is not None:
                lock.acquire()
            try:
                if self.sqlite:
                    cur.execute("BEGIN IMMEDIATE")
                results = [self._one(cur, p) for p in batch]
                if self.sqlite:
                    cur.execute("COMMIT")
                else:
                    conn.commit()
            finally:
                if lock is not None:
                    lock.release()
            return results
        except Exception as exc:  # the connection or the commit failed: nothing was stored
            log.warning("label batch of %d not stored: %s: %s", len(batch), type(exc).__name__, exc)
            self._discard_connection()
            return [ServiceError(503, UNAVAILABLE)] * len(batch)

    def _one(self, cur, pending: _Pending):
        sql, who, body = self._sql, pending.who, pending.body
        cur.execute("SAVEPOINT label")
        try:
            cur.execute(sql["query"], (body.query_id,))
            row = cur.fetchone()
            if row is None or not who.may_see(row[1]):
                raise _Fallback  # the reference gives the 404
            qid, experiment_id, status, gold, done, wanted, iteration, policy_version, pair_key = row
            now = utcnow()
            cur.execute(sql["leases"], (self._time(now), qid))
            leases = cur.fetchall()  # (id, annotator_id, live)
            mine = next((lease for lease in leases if lease[1] == who.id), None)
            if label_refusal(query_id=qid, status=status, gold=bool(gold), labels_done=done,
                             labels_wanted=wanted, annotator_id=who.id,
                             leases=[LeaseView(a, bool(live)) for _, a, live in leases]):
                raise _Fallback  # the reference path gives the 409, or the stored retry
            cur.execute(sql["seq"], (experiment_id,))
            seq = cur.fetchone()[0]
            created_at = self._time(now)
            try:
                cur.execute(sql["insert"], (seq, experiment_id, qid, who.id, body.submission_id,
                                            body.y_r, body.y_c, body.z0, body.z1, body.time_ms,
                                            iteration, policy_version, created_at))
            except self.integrity_error:
                raise _Fallback from None  # a retry, or this annotator's second label
            label_id = cur.fetchone()[0]
            complete = (not gold) and done + 1 >= wanted
            cur.execute(sql["count"], ("complete" if complete else status, qid))
            if mine is not None:
                cur.execute(sql["unlease"], (mine[0],))
            cur.execute("RELEASE SAVEPOINT label")
        except _Fallback as exc:
            cur.execute("ROLLBACK TO SAVEPOINT label")
            cur.execute("RELEASE SAVEPOINT label")
            return exc
        except Exception as exc:
            if isinstance(exc, self.engine.dialect.dbapi.OperationalError):
                raise  # the connection is gone: the whole batch fails and is retried
            cur.execute("ROLLBACK TO SAVEPOINT label")
            cur.execute("RELEASE SAVEPOINT label")
            log.exception("label %s not stored", body.submission_id)
            return ServiceError(500, "the label could not be stored")
        view = {"id": label_id, "seq": seq, "submission_id": body.submission_id,
                "experiment_id": experiment_id, "query_id": qid, "pair_key": pair_key,
                "annotator_id": who.id, "annotator": who.name, "y_r": body.y_r, "y_c": body.y_c,
                "z0": body.z0, "z1": body.z1, "time_ms": body.time_ms, "iteration": iteration,
                "policy_version": policy_version, "gold": bool(gold),
                "created_at": now.isoformat().replace("+00:00", "Z")}
        return view, True

    def _decide_slowly(self, pending: _Pending):
        try:
            with Session(self.engine, expire_on_commit=False) as session:
                return labels.submit_label(session, pending.who, pending.body)
        except ServiceError as exc:
            return exc
        except Exception as exc:
            log.warning("label %s not decided: %s", pending.body.submission_id, exc)
            return ServiceError(503, UNAVAILABLE)

    def _connection(self):
        if self._conn is None:
            self._conn = self.engine.raw_connection()
        return self._conn

    def _discard_connection(self) -> None:
        if self._conn is not None:
            try:
                self._conn.invalidate()
            except Exception:  # already broken: nothing more to release
                pass
            self._conn = None

    def _time(self, t: datetime):
        # SQLite: the text form SQLAlchemy's DateTime stores (UTC), so that stored values compare
        # as strings; PostgreSQL: the timestamp itself
        return t.strftime("%Y-%m-%d %H:%M:%S.%f") if self.sqlite else t


def _resolve_all(done: list[tuple[asyncio.Future, object]]) -> None:
    for future, result in done:
        if future.done():  # the client went away
            continue
        if isinstance(result, BaseException):
            future.set_exception(result)
        else:
            future.set_result(result)


_STATEMENTS = {
    "query": "SELECT id, experiment_id, status, gold, labels_done, labels_wanted, iteration, "
             "policy_version, pair_key FROM query WHERE id = ?",
    "leases": "SELECT id, annotator_id, expires_at > ? FROM lease "
              "WHERE query_id = ? AND active ORDER BY id DESC",
    # the experiment's next sequence number; its row stays locked until the commit, so labels
    # of one experiment commit in sequence order and a trainer's cursor never skips one
    "seq": "UPDATE experiment SET label_seq = label_seq + 1 WHERE id = ? RETURNING label_seq",
    "insert": "INSERT INTO label (seq, experiment_id, query_id, annotator_id, submission_id, y_r, "
              "y_c, z0, z1, time_ms, iteration, policy_version, created_at) "
              "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?) RETURNING id",
    "count": "UPDATE query SET labels_done = labels_done + 1, status = ? WHERE id = ?",
    "unlease": "UPDATE lease SET active = FALSE WHERE id = ?",
}

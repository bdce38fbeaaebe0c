"""The database engine and its migrations.

SQLite: WAL (readers do not block the writer), a busy timeout instead of "database is locked",
foreign keys on, and BEGIN IMMEDIATE so every transaction takes the write lock up front: a
lease or a label is decided on a snapshot no one else can change before it commits.
PostgreSQL: pre-ping pooled connections, so a restarted server is picked up by itself."""

from __future__ import annotations

import threading
import weakref
from pathlib import Path

from alembic import command
from alembic.config import Config
from sqlalchemy import Engine, create_engine, event

from cbrlhf.labeling.core.config import Settings

ALEMBIC_DIR = Path(__file__).parent / "alembic"
_WRITE_LOCKS: weakref.WeakKeyDictionary[Engine, threading.Lock] = weakref.WeakKeyDictionary()


def sqlite_write_lock(engine: Engine) -> threading.Lock:
    """The FIFO mutex this process's writers take before SQLite's write lock (see below): for
    code that writes through a raw DB-API connection, where the engine's events do not fire."""
    return _WRITE_LOCKS[engine]


def make_engine(url: str, sqlite_synchronous: str = "FULL") -> Engine:
    if url.startswith("sqlite"):
        path = url.split("///", 1)[-1]
        if path and path != ":memory:":
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30},
                               pool_size=8, max_overflow=8)

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn, _record):
            dbapi_conn.isolation_level = None  # transactions are begun by the hook below
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute(f"PRAGMA synchronous={sqlite_synchronous}")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA busy_timeout=30000")
            cur.close()

        # Threads of this process queue for the write lock on a mutex (first come, first
        # served) rather than in SQLite's busy handler, which sleeps up to 100 ms per retry
        # and lets latecomers overtake: same throughput, a far shorter tail.
        writer = threading.Lock()
        _WRITE_LOCKS[engine] = writer

        @event.listens_for(engine, "begin")
        def _begin_immediate(conn):
            writer.acquire()
            conn.info["holds_writer"] = True
            try:
                conn.exec_driver_sql("BEGIN IMMEDIATE")
            except BaseException:
                _release(conn.info)
                raise

        def _release(info):
            if info.pop("holds_writer", False):
                writer.release()

        @event.listens_for(engine, "commit")
        def _after_commit(conn):
            _release(conn.info)

        @event.listens_for(engine, "rollback")
        def _after_rollback(conn):
            _release(conn.info)

        @event.listens_for(engine, "checkin")
        def _checkin(_dbapi_conn, record):  # a connection returned mid-transaction
            _release(record.info)

        return engine
    # Text as text on any server encoding: on a database created as SQL_ASCII (initdb in the
    # C locale) psycopg would otherwise hand back bytes, and SQLAlchemy fails on connect.
    return create_engine(url, pool_pre_ping=True, pool_size=10, max_overflow=10,
                         connect_args={"client_encoding": "utf8"})


def alembic_config(engine: Engine) -> Config:
    cfg = Config()
    cfg.set_main_option("script_location", str(ALEMBIC_DIR))
    cfg.attributes["engine"] = engine
    return cfg


def upgrade(engine: Engine, revision: str = "head") -> None:
    """Bring the schema to `revision` (idempotent; run at every start)."""
    command.upgrade(alembic_config(engine), revision)


def current_revision(engine: Engine) -> str | None:
    from alembic.runtime.migration import MigrationContext

    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def engine_for(settings: Settings) -> Engine:
    return make_engine(settings.resolved_database_url, settings.sqlite_synchronous)

"""The FastAPI application: `create_app(settings)`; `cbrlhf serve` runs it with uvicorn."""

from __future__ import annotations

import gc
import logging
import re
from contextlib import asynccontextmanager

from fastapi import APIRouter, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from sqlalchemy import text
from sqlalchemy.exc import DBAPIError, IntegrityError, OperationalError
from sqlmodel import Session
from starlette.exceptions import HTTPException as StarletteHTTPException

from cbrlhf.labeling import db, identity
from cbrlhf.labeling.api.deps import AuthThrottle, PrincipalCache
from cbrlhf.labeling.api.routes import accounts, experiments, labels, queries, trajectories
from cbrlhf.labeling.core.config import Settings
from cbrlhf.labeling.core.security import SecurityHeaders
from cbrlhf.labeling.errors import DATABASE_DOWN, RETRY_AFTER_S, ServiceError
from cbrlhf.labeling.label_writer import LabelWriter
from cbrlhf.labeling.limits import AnswerHoldsNoTransaction, BodyGate
from cbrlhf.labeling.schemas import ERROR_RESPONSES

log = logging.getLogger("cbrlhf.labeling")
API_PREFIX = "/api/v1"


def create_app(settings: Settings | None = None, engine=None) -> FastAPI:
    """Build the app. Raises SettingsError (before serving anything) when the settings are not
    safe to run with, e.g. no admin token outside dev mode."""
    settings = settings or Settings()
    admin_token = settings.admin_token_value
    preset_tokens = settings.bootstrap_tokens()
    engine = engine or db.engine_for(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        # after uvicorn has set up its loggers: the access log must not keep clip signatures
        access = logging.getLogger("uvicorn.access")
        if not any(isinstance(f, RedactSignatures) for f in access.filters):
            access.addFilter(RedactSignatures())
        yield
        app.state.label_writer.close()
        engine.dispose()

    db.upgrade(engine)
    with Session(engine) as session:
        identity.ensure_token(session, admin_token)
        for name, role, token in preset_tokens:
            identity.ensure_token(session, token, name, role)
    settings.clip_dir.mkdir(parents=True, exist_ok=True)

    app = FastAPI(title="cbrlhf labeling service", version="1",
                  description="Experiments, trajectory clips, queries and y_r / y_c / z labels "
                              "for constrained RL from human feedback.",
                  lifespan=lifespan)
    app.state.settings = settings
    app.state.engine = engine
    app.state.principals = PrincipalCache()
    app.state.label_writer = LabelWriter(engine)

    api = APIRouter(prefix=API_PREFIX, responses=ERROR_RESPONSES)
    # the annotators' hot paths first: routes are matched in order
    for module in (labels, queries, trajectories, experiments, accounts):
        api.include_router(module.router)
    app.include_router(api)

    @app.get("/livez", tags=["health"])
    async def livez():
        """The process answers (no database work): a liveness probe."""
        return {"status": "ok"}

    @app.get("/healthz", tags=["health"])
    def healthz():
        """Ready to serve: the database answers too (503 when it does not)."""
        try:
            with engine.connect() as conn:
                conn.execute(text("SELECT 1"))
        except (OperationalError, DBAPIError):
            return JSONResponse({"status": "unavailable", "database": "unreachable"}, 503)
        return {"status": "ok", "database": engine.dialect.name}

    _install_error_handlers(app)
    app.add_middleware(BodyGate, settings=settings)
    # no answer, of any size or speed, holds a transaction while its client reads it
    app.add_middleware(AnswerHoldsNoTransaction)
    # outermost: failed authentications are throttled before any lookup (api/deps.py), and
    # every answer carries the browser security headers (core/security.py)
    app.add_middleware(AuthThrottle, burst=settings.auth_failure_burst,
                       per_s=settings.auth_failures_per_s)
    app.add_middleware(SecurityHeaders)
    if settings.webui_dir.is_dir():  # last: the API routes above take precedence
        app.mount("/", StaticFiles(directory=settings.webui_dir, html=True), name="webui")
    return app


def tune_gc_for_serving() -> None:
    """For a process that only serves, once the app is built. The objects made at start-up
    (the app, its models and routes, SQLAlchemy's and pydantic's caches) live as long as the
    process: moved out of the collector's reach, a full collection under load takes ~1 ms
    instead of up to 65 ms, which was the latency tail of every request. Young collections run
    less often: each request makes thousands of short-lived objects, and collecting every 700
    allocations cost 3-5 % of the event loop."""
    gc.collect()
    gc.freeze()
    gc.set_threshold(10_000, 10, 10)


class RedactSignatures(logging.Filter):
    """Blanks the `sig=` of signed clip URLs in access log lines: a signature is a credential
    for its clip until it expires. (Tokens travel in headers, which are never logged.)"""

    _SIG = re.compile(r"(sig=)[^&\s]*")

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.args, tuple) and any("sig=" in str(a) for a in record.args):
            record.args = tuple(self._SIG.sub(r"\1[redacted]", a) if isinstance(a, str) else a
                                for a in record.args)
        return True


def _install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ServiceError)
    async def service_error(_: Request, exc: ServiceError):
        headers = {"WWW-Authenticate": "Bearer"} if exc.status == 401 else None
        return JSONResponse({"detail": exc.message}, exc.status, headers=headers)

    @app.exception_handler(RequestValidationError)
    async def invalid(_: Request, exc: RequestValidationError):
        errors = exc.errors()
        parts = []
        for e in errors:
            where = ".".join(str(p) for p in e.get("loc", ()) if p != "body") or "request"
            msg = str(e.get("msg", "invalid")).removeprefix("Value error, ")
            parts.append(f"{where}: {msg}")
        safe = [{"loc": list(e.get("loc", ())), "msg": str(e.get("msg")), "type": e.get("type")}
                for e in errors]
        return JSONResponse({"detail": "; ".join(parts), "errors": safe}, 422)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(_: Request, exc: StarletteHTTPException):
        return JSONResponse({"detail": exc.detail}, exc.status_code, headers=exc.headers)

    @app.exception_handler(IntegrityError)
    async def conflict(_: Request, exc: IntegrityError):
        # the routes check what they can first; a constraint that still fails (a race with
        # another writer) is a conflict with the stored state, not a server fault
        log.info("constraint failed: %s", type(exc.orig).__name__)
        return JSONResponse({"detail": "the change conflicts with the stored data (a constraint "
                                       "of the database refused it); reload and retry"}, 409)

    @app.exception_handler(OperationalError)
    async def database_down(_: Request, exc: OperationalError):
        log.warning("database unavailable: %s", type(exc.orig).__name__)
        return JSONResponse({"detail": DATABASE_DOWN}, 503,
                            headers={"Retry-After": RETRY_AFTER_S})

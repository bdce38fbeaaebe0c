"""Settings of the labeling service, read from CBRLHF_* environment variables (or a .env file)."""

from __future__ import annotations

import secrets
from functools import cached_property
from pathlib import Path

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict

# Values people paste from examples; outside dev mode the service refuses to run with them.
WEAK_ADMIN_TOKENS = {"admin", "changeme", "change-me", "secret", "password", "token", "dev", "test"}
MIN_ADMIN_TOKEN_CHARS = 16

# What one client may hold of the service: the defaults of the settings of the same names
# (docs/reliability.md, "Limits"). A head of 64 KiB and 100 fields is far beyond any client of
# this API (a bearer token and a few headers: < 2 KiB) and stops the parser's quadratic growth
# of long values long before it costs the event loop anything.
MAX_HEAD_BYTES = 64 * 1024
AUTH_FAILURE_BURST = 20
"""Failed authentications one client address may make at once..."""
AUTH_FAILURES_PER_S = 1.0
"""...and how fast it gets them back (docs/reliability.md)."""
MAX_HEADERS = 100
# A body has as long between two reads as a head has in all (header_timeout_s); in total 120 s
# lets a 50 MiB clip upload on a 4 Mbit/s link finish, and no trickle hold a connection longer.
BODY_IDLE_TIMEOUT_S = 10.0
BODY_TIMEOUT_S = 120.0
# By default one address may hold a fifth of max_connections (200 of 1,000): five addresses,
# not one, would have to collude to fill the pool, and it is still far more than one host of
# this service's clients opens (the load test: 68 from loopback; a browser: 6) or ~50 browsers
# behind one NAT.
CONNECTIONS_PER_ADDRESS_SHARE = 5


class SettingsError(RuntimeError):
    """The service cannot start with these settings; the message says what to change."""


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="CBRLHF_", env_file=".env", extra="ignore")

    data_dir: Path = Path("cbrlhf-data")
    """Working data directory: the default SQLite file and the uploaded clips live here."""
    database_url: str | None = None
    """SQLAlchemy URL; default sqlite:///<data_dir>/cbrlhf.db. PostgreSQL:
    postgresql+psycopg://user:password@host:5432/db."""
    admin_token: SecretStr | None = None
    """The first admin token. Required unless dev is set."""
    trainer_token: SecretStr | None = None
    """Optional: a trainer token installed at start (user "trainer"), for deployments where
    the trainer cannot be handed a token made at run time (docker compose)."""
    oracle_token: SecretStr | None = None
    """Optional: an oracle token installed at start (user "oracle")."""
    dev: bool = False
    """Local/dev mode: without an admin token, one is generated and written to
    <data_dir>/admin-token (readable by the owner only)."""
    secret_key: SecretStr | None = None
    """Key that signs clip URLs; default derived from the admin token."""
    lease_ttl_s: float = Field(300.0, gt=0)
    """A leased query goes back to the queue after this many seconds without a label."""
    max_clip_bytes: int = Field(50 * 1024 * 1024, gt=0)
    clip_url_ttl_s: float = Field(300.0, gt=0)
    """How long a signed clip URL (from GET /queries/next) is valid: it is a grant that does
    not ask whether its token was revoked since, so it is as short as the lease it comes with
    (lease_ttl_s); a browser that plays a clip again later asks for the query again, and gets
    fresh URLs."""
    ray_address: str | None = None
    """Ray's job server (http://head:8265): experiments created with `launch` run there."""
    public_url: str | None = None
    """The URL at which jobs on the cluster reach this service (default: the URL the launch
    request came to)."""
    runs_dir: str = "runs"
    """Where launched runs keep their run directories (on the cluster's nodes)."""
    webui_dir: Path = Path(__file__).resolve().parents[3] / "webui"
    """The browser pages (labeling at /, dashboard at /dashboard.html)."""
    header_timeout_s: float = Field(10.0, gt=0)
    """A connection that has not sent a whole request head (line and headers) this long after
    it opened, or after its previous answer, is closed."""
    max_connections: int = Field(1000, ge=1)
    """Open connections and running requests at most; beyond it new requests get a 503."""
    # What one client may hold of the service (services/labeling/limits.py).
    max_connections_per_address: int | None = Field(None, ge=0)
    """Open connections from one client address at most (an IPv6 address counts by its /64),
    so one address cannot take the whole pool of max_connections; a connection beyond it is
    answered 503 and closed. Default: a fifth of max_connections. 0: no per-address cap
    (behind a reverse proxy, which is one address: let the proxy cap each client,
    docs/deployment.md)."""
    max_head_bytes: int = Field(MAX_HEAD_BYTES, ge=1024)
    """The largest request head (request line and headers); beyond it a 431, counted before
    the bytes reach the HTTP parser."""
    max_headers: int = Field(MAX_HEADERS, ge=8)
    """Header fields in one request at most; beyond it a 431."""
    body_idle_timeout_s: float = Field(BODY_IDLE_TIMEOUT_S, gt=0)
    """A request body that sends nothing for this long (while the server is ready to read) is
    cut off: a 408 if no answer has started, else the connection is closed."""
    body_timeout_s: float = Field(BODY_TIMEOUT_S, gt=0)
    """A whole request body must arrive within this long after its headers."""
    max_json_bytes: int = Field(8 * 1024 * 1024, gt=0)
    """The largest JSON request body (a batch of trajectories with per-step values is the
    largest kind); clip uploads have max_clip_bytes."""
    auth_failure_burst: int = Field(AUTH_FAILURE_BURST, ge=1)
    """Failed authentications (401) one client address may make at once before it is
    answered 429..."""
    auth_failures_per_s: float = Field(AUTH_FAILURES_PER_S, gt=0)
    """...and how many it gets back a second."""
    sqlite_synchronous: str = Field("FULL", pattern="^(FULL|NORMAL|EXTRA)$")
    """FULL: a label answered 2xx survives power loss, not only a crash of the process."""

    @property
    def connections_per_address(self) -> int:
        """max_connections_per_address as it applies (0: no cap)."""
        if self.max_connections_per_address is not None:
            return self.max_connections_per_address
        return max(1, self.max_connections // CONNECTIONS_PER_ADDRESS_SHARE)

    @property
    def clip_dir(self) -> Path:
        return self.data_dir / "clips"

    @property
    def resolved_database_url(self) -> str:
        return self.database_url or f"sqlite:///{self.data_dir / 'cbrlhf.db'}"

    @property
    def admin_token_path(self) -> Path:
        """Where dev mode writes the generated admin token."""
        return self.data_dir / "admin-token"

    @cached_property
    def admin_token_value(self) -> str:
        """The admin token to install; generated (and written down) in dev mode."""
        token = self.admin_token.get_secret_value() if self.admin_token else ""
        if token and (token.lower() in WEAK_ADMIN_TOKENS or len(token) < MIN_ADMIN_TOKEN_CHARS):
            if not self.dev:
                raise SettingsError(
                    f"CBRLHF_ADMIN_TOKEN is a default or short value; use at least "
                    f"{MIN_ADMIN_TOKEN_CHARS} random characters, e.g. "
                    f"`python -c 'import secrets; print(secrets.token_urlsafe(32))'`")
        if token:
            return token
        if not self.dev:
            raise SettingsError(
                "CBRLHF_ADMIN_TOKEN is not set. Set it to a long random string, or run in "
                "local/dev mode (--dev or CBRLHF_DEV=1), where one is generated for you.")
        path = self.admin_token_path
        if path.exists():
            return path.read_text().strip()
        self.data_dir.mkdir(parents=True, exist_ok=True)
        token = "cbr_" + secrets.token_urlsafe(32)
        path.touch(mode=0o600)
        path.write_text(token + "\n")
        return token

    def bootstrap_tokens(self) -> list[tuple[str, str, str]]:
        """(name, role, token) of the preset tokens, each checked like the admin token."""
        out = []
        for name, secret in (("trainer", self.trainer_token), ("oracle", self.oracle_token)):
            token = secret.get_secret_value() if secret else ""
            if not token:
                continue
            if not self.dev and (token.lower() in WEAK_ADMIN_TOKENS
                                 or len(token) < MIN_ADMIN_TOKEN_CHARS):
                raise SettingsError(f"CBRLHF_{name.upper()}_TOKEN is a default or short value; "
                                    f"use at least {MIN_ADMIN_TOKEN_CHARS} random characters")
            out.append((name, name, token))
        return out

    @cached_property
    def signing_key(self) -> bytes:
        if self.secret_key:
            return self.secret_key.get_secret_value().encode()
        import hashlib

        return hashlib.sha256(b"cbrlhf-clip-url:" + self.admin_token_value.encode()).digest()

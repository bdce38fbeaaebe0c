"""The labeling service: experiments, trajectories and clips, queries with leases, labels in the
paper's encoding, trainer metrics. FastAPI + SQLModel; SQLite by default, PostgreSQL in
deployment; the schema is owned by the Alembic migrations in `alembic/`."""

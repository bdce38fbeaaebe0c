# Stand-in for postgres:15, built from Debian's postgresql-15: the same environment
# (POSTGRES_USER, POSTGRES_PASSWORD, POSTGRES_DB, PGDATA), volume path and entry point
# behaviour as the official image, as far as docker-compose.yml uses them.
FROM cbrlhf-test/bookworm:minbase
RUN apt-get update \
    && apt-get install -y --no-install-recommends postgresql-15 \
    && rm -rf /var/lib/apt/lists/*
ENV PATH=/usr/lib/postgresql/15/bin:$PATH \
    PGDATA=/var/lib/postgresql/data
COPY postgres-entrypoint.sh /usr/local/bin/docker-entrypoint.sh
ENTRYPOINT ["docker-entrypoint.sh"]
CMD ["postgres"]

# Stand-in for python:3.11-slim, built from Debian packages (no registry is reachable in the
# test): Python 3.11 with python and pip on /usr/local/bin, like the official image.
FROM cbrlhf-test/bookworm:minbase
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 python3-venv \
    && rm -rf /var/lib/apt/lists/* \
    && python3 -m venv /usr/local
# The machine's CA bundle, so that pip reaches PyPI through its TLS proxy; only in the test.
COPY ca-bundle.crt /etc/ssl/certs/test-ca-bundle.crt
ENV PIP_CERT=/etc/ssl/certs/test-ca-bundle.crt \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_DEFAULT_TIMEOUT=180
CMD ["python3"]

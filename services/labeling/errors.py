"""Errors the service answers with: an HTTP status and a message for people."""

from __future__ import annotations


class ServiceError(Exception):
    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status
        self.message = message


def not_found(what: str) -> ServiceError:
    return ServiceError(404, f"{what} not found")


DATABASE_DOWN = "the database is unavailable; retry in a few seconds"
RETRY_AFTER_S = "2"

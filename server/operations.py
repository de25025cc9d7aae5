"""The server's side of the operation table (`tcsm.schemas.operations`): the REST route of an
operation, and its query parameters and body read into the table's models with REST's error
messages, so that the bus refuses a bad request in the same words as REST."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from fastapi import APIRouter
from pydantic import BaseModel, ValidationError

from tcsm.schemas.operations import OPERATIONS, Operation
from tcsm.server.service import ServiceError


def route(router: APIRouter, name: str, **options):
    """The decorator of operation `name`'s REST route: method, path, status and answer model from
    the table (the path relative to the router's prefix)."""
    op = OPERATIONS[name]
    if op.answer is not None:
        options.setdefault("response_model", op.answer)
    if op.status != 200:
        options["status_code"] = op.status
    return router.api_route(op.path.removeprefix(router.prefix), methods=[op.method], **options)


def describe(error: dict) -> str:
    """One pydantic or FastAPI validation error, with where it is (`loc`) in words."""
    where = ".".join(str(p) for p in error.get("loc", ()) if p != "body") or "request"
    if error.get("loc", ("",))[0] == "query":
        where = f"query parameter {'.'.join(str(p) for p in error['loc'][1:])!r}"
    elif error.get("loc", ("",))[0] == "path":
        where = f"path parameter {'.'.join(str(p) for p in error['loc'][1:])!r}"
    elif error.get("loc", ("",))[0] == "body":
        where = f"body field {'.'.join(str(p) for p in error['loc'][1:]) or '(root)'!r}"
    return f"{where}: {error.get('msg', 'invalid')}"


def _validated(model: type[BaseModel], value: Any, where: str) -> BaseModel:
    try:
        return model.model_validate(value)
    except ValidationError as error:
        raise ServiceError(
            "; ".join(describe({**e, "loc": (where, *e["loc"])}) for e in error.errors()), 422
        ) from None


def read_params(op: Operation, params: Mapping[str, str]) -> BaseModel | None:
    """The operation's query parameters (strings) as its params model; 422 as REST says it."""
    return None if op.params is None else _validated(op.params, dict(params), "query")


def read_body(op: Operation, tree: Any) -> BaseModel:
    """A decoded body (JSON or msgpack, arrays allowed) as the operation's body model; 422 as REST
    says it."""
    if isinstance(tree, dict):
        tree = {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in tree.items()}
    return _validated(op.body_model, tree, "body")

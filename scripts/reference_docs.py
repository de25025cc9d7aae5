"""Write the references of docs/ from the code: `python scripts/reference_docs.py` (`--check`:
exit 1 naming each stale file, writing nothing; tests/test_docs.py runs it).

- docs/CLI.md from the argparse parsers the `tcsm.commands` entry points register (each
  command's `--help`, 100 columns wide);
- docs/API.md from the operation table (`tcsm.schemas.operations`: REST route, zenoh key, scope,
  retries) and the OpenAPI document (what each route does, its parameters and their limits);
- docs/SETTINGS.md from the settings models: `MapSettings`, `Store`'s arguments, `ServerSettings`
  and `AgentSettings`, each setting's default read from the code and its meaning from its
  description (pydantic) or its attribute docstring (dataclasses).

So a reference cannot drift from the code: whoever changes an option, a route or a setting
regenerates the file, and CI fails until they do.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import os
import re
import sys
import textwrap
import typing
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
HELP_COLUMNS = 100


def _notice(what: str) -> str:
    return (
        f"<!-- Generated from {what} by `python scripts/reference_docs.py`: do not edit by hand;\n"
        "     tests/test_docs.py fails when this file is stale. -->\n"
    )


# ---------------------------------------------------------------------------------------- CLI


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _help(parser: argparse.ArgumentParser) -> str:
    # argparse wraps to the terminal's width: fixed, so the file is the same on every machine.
    os.environ["COLUMNS"] = str(HELP_COLUMNS)
    return parser.format_help().rstrip() + "\n"


def cli_reference() -> str:
    from tcsm.schemas.cli import build_parser

    root = build_parser()
    sections: list[tuple[str, argparse.ArgumentParser]] = []

    def walk(name: str, parser: argparse.ArgumentParser) -> None:
        sections.append((name, parser))
        for sub_name, sub in _subcommands(parser).items():
            walk(f"{name} {sub_name}", sub)

    for name, parser in _subcommands(root).items():
        walk(f"tcsm {name}", parser)
    out = [
        "# CLI reference\n",
        _notice("the argparse parsers"),
        "\n",
        "Every `tcsm` command and option, as `--help` prints them. What the commands are for, "
        "with examples: the [README](../README.md) and the guides in this folder.\n\n",
    ]
    out += [f"- [`{name}`](#{name.replace(' ', '-')})\n" for name, _ in sections]
    for name, parser in sections:
        out += [f"\n## {name}\n\n```text\n", _help(parser), "```\n"]
    return "".join(out)


# ---------------------------------------------------------------------------------------- API


def _schema_type(schema: dict) -> str:
    if "anyOf" in schema:
        return " or ".join(_schema_type(s) for s in schema["anyOf"])
    if "$ref" in schema:
        return schema["$ref"].rsplit("/", 1)[-1]
    if schema.get("type") == "array":
        return f"array of {_schema_type(schema.get('items', {}))}"
    if "enum" in schema:
        return " \\| ".join(f"`{v}`" for v in schema["enum"])
    return schema.get("type", "any")


def _limits(schema: dict) -> str:
    words = {
        "minimum": ">=",
        "exclusiveMinimum": ">",
        "maximum": "<=",
        "exclusiveMaximum": "<",
        "minLength": "length >=",
        "maxLength": "length <=",
    }
    found = [f"{word} {schema[key]}" for key, word in words.items() if key in schema]
    for option in schema.get("anyOf", []):
        found += [f"{word} {option[key]}" for key, word in words.items() if key in option]
    return ", ".join(found)


def _cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def _parameters_table(parameters: list[dict]) -> list[str]:
    rows = [
        "| parameter | in | type | default | limits | meaning |\n",
        "|---|---|---|---|---|---|\n",
    ]
    for parameter in parameters:
        schema = parameter.get("schema", {})
        default = (
            f"`{schema['default']}`"
            if "default" in schema
            else ("required" if parameter.get("required") else "none")
        )
        rows.append(
            f"| `{parameter['name']}` | {parameter['in']} | {_cell(_schema_type(schema))} | "
            f"{_cell(default)} | {_cell(_limits(schema))} | "
            f"{_cell(parameter.get('description', schema.get('description', '')))} |\n"
        )
    return rows


def _annotation(annotation) -> str:
    """A field's type in words: `weighted` or `replace` for a Literal, list[float], str or None."""
    if typing.get_origin(annotation) is typing.Literal:
        return " or ".join(f"`{value}`" for value in typing.get_args(annotation))
    if isinstance(annotation, type):
        return annotation.__name__
    return str(annotation).replace("typing.", "")


def _model_table(model) -> list[str]:
    rows = ["| field | type | default | meaning |\n", "|---|---|---|---|\n"]
    for name, field in model.model_fields.items():
        default = "required" if field.is_required() else f"`{field.default}`"
        kind = _annotation(field.annotation)
        rows.append(
            f"| `{name}` | {_cell(kind)} | {_cell(default)} | {_cell(field.description or '')} |\n"
        )
    return rows


def _zenoh_key(operation) -> str:
    kind, name = operation.key_kind
    return {
        "q": f"`tcsm/<map>/q/{name}` (get)",
        "admin": f"`tcsm/<map>/admin/{name}` (get)",
        "ingest": "`tcsm/<map>/ingest` (get), or a put on `tcsm/<map>/obs/<agent>`",
        "put": f"a put on `tcsm/<map>/agents/<agent>/{name}`",
        "maps": "`tcsm/@/maps` (get)",
    }.get(kind, "none (REST only)")


def api_reference() -> str:
    from tcsm.schemas.operations import OPERATIONS
    from tcsm.server.app import create_app

    document = create_app().openapi()
    paths = document["paths"]
    out = [
        "# REST and zenoh reference\n",
        _notice("the operation table (`tcsm.schemas.operations`) and the OpenAPI document"),
        "\n",
        "Every operation a client can ask of a tcsm server. Each is one row of the operation "
        "table, from which the REST routes, the zenoh bus and `MapClient` are built, so the two "
        "transports take the same parameters, with the same defaults, limits, scopes and error "
        "messages. Over zenoh, a query's parameters are the key's selector parameters "
        "(`tcsm/home/q/semantic?label=chair`). How the service behaves (errors, costs, access, "
        "the delta stream): [SERVER.md](SERVER.md). The OpenAPI document itself is served at "
        "`/openapi.json`, with Swagger UI at `/docs`.\n\n",
        "| operation | REST | zenoh | scope | retried |\n",
        "|---|---|---|---|---|\n",
    ]
    documented_paths: set[tuple[str, str]] = set()
    for op in OPERATIONS.values():
        rest = f"`{op.method} {op.path}`" if op.method else "none (zenoh only)"
        out.append(
            f"| [`{op.name}`](#{op.name}) | {rest} | {_zenoh_key(op)} | "
            f"{op.scope or 'none'} | {'yes' if op.safe_to_retry else 'no'} |\n"
        )
    for op in OPERATIONS.values():
        out += [f"\n## {op.name}\n\n"]
        rest_op = paths.get(op.path, {}).get(op.method.lower(), {}) if op.method else {}
        if op.method:
            documented_paths.add((op.path, op.method.lower()))
            out.append(
                f"`{op.method} {op.path}` (answers {op.status}); zenoh: {_zenoh_key(op)}; "
                f"scope: {op.scope or 'none'}.\n\n"
            )
        else:
            out.append(f"zenoh only: {_zenoh_key(op)}; scope: {op.scope or 'none'}.\n\n")
        description = rest_op.get("description") or (op.answer.__doc__ if op.answer else "") or ""
        if description:
            out.append(textwrap.dedent(description).strip() + "\n\n")
        parameters = [p for p in rest_op.get("parameters", []) if p["in"] == "query"]
        if not parameters and op.params is not None:
            parameters = [
                {
                    "name": name,
                    "in": "query",
                    "required": field.is_required(),
                    "description": field.description or "",
                    "schema": {"default": field.default} if not field.is_required() else {},
                }
                for name, field in op.params.model_fields.items()
            ]
        if parameters:
            out += _parameters_table(parameters) + ["\n"]
        if op.body:
            model = f" (`{op.body_model.__name__}`)" if op.body_model else ""
            kind = (
                "JSON"
                if op.body == "json"
                else (
                    "a frame or a voxel observation, msgpack or JSON ([wire "
                    "format](MAP.md#wire-format))"
                    if op.body_model is None
                    else "msgpack or JSON, arrays allowed"
                )
            )
            out.append(f"Body: {kind}{model}.\n\n")
            if op.body_model is not None:
                out += _model_table(op.body_model) + ["\n"]
        if op.answer is not None:
            for model in getattr(op.answer, "__args__", (op.answer,)):
                fields = ", ".join(f"`{name}`" for name in model.model_fields)
                out.append(f"Answer: `{model.__name__}` (`tcsm.schemas.api`): {fields}.\n\n")
    rest_only = [
        (path, method, spec)
        for path, methods in paths.items()
        for method, spec in methods.items()
        if (path, method) not in documented_paths
    ]
    if rest_only:
        out.append(
            "\n## REST only\n\nRoutes of the server outside the operation table (the dashboard "
            "and the service's own health):\n\n| route | what |\n|---|---|\n"
        )
        for path, method, spec in rest_only:
            out.append(f"| `{method.upper()} {path}` | {_cell(spec.get('description', ''))} |\n")
    return "".join(out)


# ----------------------------------------------------------------------------------- settings


def attribute_docstrings(cls) -> dict[str, str]:
    """A class's attribute docstrings: the string literal written right after each annotated
    attribute (the convention Sphinx and PEP 257 name), read from its source."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    docs = {}
    for statement, following in zip(body, body[1:], strict=False):
        if (
            isinstance(statement, ast.AnnAssign)
            and isinstance(statement.target, ast.Name)
            and isinstance(following, ast.Expr)
            and isinstance(following.value, ast.Constant)
            and isinstance(following.value.value, str)
        ):
            docs[statement.target.id] = " ".join(following.value.value.split())
    return docs


def argument_docs(function) -> dict[str, str]:
    """A function's arguments as its docstring's `Arguments:` list says them: "- `name`: text",
    continued on lines indented further."""
    docs: dict[str, str] = {}
    name = None
    for line in inspect.cleandoc(function.__doc__ or "").split("Arguments:", 1)[-1].splitlines():
        item = re.match(r"^- `(\w+)`: (.*)$", line.strip())
        if item:
            name = item.group(1)
            docs[name] = item.group(2)
        elif name and line.startswith("  ") and line.strip():
            docs[name] += " " + line.strip()
        else:
            name = None
    return docs


def _settings_table(rows: list[tuple[str, object, str]]) -> list[str]:
    out = ["| setting | default | meaning |\n", "|---|---|---|\n"]
    for name, default, meaning in rows:
        out.append(f"| `{name}` | `{default}` | {_cell(meaning)} |\n")
    return out


def _dataclass_rows(cls) -> list[tuple[str, object, str]]:
    docs = attribute_docstrings(cls)
    missing = [f.name for f in dataclasses.fields(cls) if f.name not in docs]
    if missing:
        raise SystemExit(
            f"{cls.__qualname__} has settings without an attribute docstring: {missing}"
        )
    return [(f.name, f.default, docs[f.name]) for f in dataclasses.fields(cls)]


def settings_reference() -> str:
    from tcsm.agent.nav.navigator import AgentSettings
    from tcsm.server.map_types import MapSettings
    from tcsm.server.settings import ServerSettings
    from tcsm.server.store import Store

    store_docs = argument_docs(Store.__init__)
    store_rows = []
    for name, parameter in inspect.signature(Store).parameters.items():
        if name not in store_docs:
            raise SystemExit(f"Store's argument {name} is not in its docstring's Arguments")
        store_rows.append((name, parameter.default, store_docs[name]))
    server_rows = [
        (name, field.default, field.description or "")
        for name, field in ServerSettings.model_fields.items()
    ]
    out = [
        "# Settings reference\n",
        _notice("the settings models"),
        "\n",
        "## Map settings\n\n",
        "A map's settings, fixed when it is created (`tcsm.server.MapSettings`; over REST and "
        "zenoh the fields of `create_map`'s body, with the same defaults):\n\n",
    ]
    out += _settings_table(_dataclass_rows(MapSettings))
    out += ["\n## Store settings\n\nArguments of `tcsm.server.store.Store`:\n\n"]
    out += _settings_table(store_rows)
    out += [
        "\n## Server settings\n\n",
        "`tcsm serve` takes each setting as a flag (`--max-body-bytes`), an environment variable "
        "(`TCSM_MAX_BODY_BYTES`) or a key of the TOML file given with `--config`, in that order "
        "of precedence (`tcsm.server.settings.ServerSettings`). "
        "[`deploy/tcsm.toml`](../deploy/tcsm.toml) is such a file with every setting.\n\n",
    ]
    out += _settings_table(server_rows)
    out += [
        "\n## Agent settings\n\n",
        "`tcsm.agent.nav.navigator.AgentSettings`, per agent (`tcsm agent` sets `memory` and "
        "`max_steps`):\n\n",
    ]
    out += _settings_table(_dataclass_rows(AgentSettings))
    return "".join(out)


REFERENCES = {"CLI.md": cli_reference, "API.md": api_reference, "SETTINGS.md": settings_reference}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--check",
        action="store_true",
        help="write nothing; exit 1 naming every file that differs from the code",
    )
    args = parser.parse_args(argv)
    stale = []
    for name, generate in REFERENCES.items():
        path = DOCS / name
        text = generate()
        if path.exists() and path.read_text() == text:
            continue
        if args.check:
            stale.append(name)
        else:
            path.write_text(text)
            print(f"wrote {path.relative_to(ROOT)}")
    if stale:
        print(
            f"stale: {', '.join('docs/' + s for s in stale)}; run python scripts/reference_docs.py",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The scenario reference, generated from ``hil.config.scenario``'s dataclasses while the site is built.

``{scenario-reference}`` in a page becomes one table per scenario table: every key, its type, its
default (or "required"), unit, meaning, range and the checks made when a scenario is loaded. Everything is
read from the code at build time, so the page cannot go stale:

- keys, types and defaults from ``dataclasses.fields`` and ``typing.get_type_hints``, starting at
  ``hil.config.scenario.Scenario`` and following every field whose type is a dataclass;
- meanings from a field's ``metadata`` (``doc``, ``help`` or ``meaning``), else from the comment at
  the end of the field's line or on the lines just above it, else from the comment at the end of
  the key's line in a shipped scenario file (``hil/config/scenarios/*.toml``);
- ranges and choices from a field's ``metadata`` (``min``, ``max``, ``min_open``, ``max_open``,
  ``choices``, as ``hil.config.scenario.value`` declares them), or from a module-level table of ranges (a
  dict named ``*RANGE*``, ``*LIMIT*`` or ``*BOUND*`` keyed by ``section.key``); and the cross-field
  checks from the ``need(condition, "key", "what")`` calls in ``validate()``;
- the TOML name of a section from the module's ``FILE_KEYS`` (``arm_bus`` is ``[bus.arm]``).
"""

from __future__ import annotations

import ast
import dataclasses
import importlib
import inspect
import io
import json
import math
import re
import textwrap
import tokenize
import typing

from docutils import nodes
from sphinx.util.docutils import SphinxDirective

MODULE = "hil.config.scenario"
ROOT = "Scenario"
SKIP = {"path"}  # set by the loader, not a key of the file


def unwrap(hint):
    """(the dataclass a field's type is a table of, "table" | "array" | None, the type without Annotated)."""
    if typing.get_origin(hint) is typing.Annotated:
        hint = typing.get_args(hint)[0]
    if dataclasses.is_dataclass(hint):
        return hint, "table", hint
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if typing.get_origin(hint) is list and len(args) == 1 and dataclasses.is_dataclass(args[0]):
        return args[0], "array", hint
    if len(args) == 1 and dataclasses.is_dataclass(args[0]):  # Optional[Section]
        return args[0], "table", hint
    return None, None, hint


def annotated_doc(hint) -> str:
    if typing.get_origin(hint) is typing.Annotated:
        return " ".join(str(a) for a in typing.get_args(hint)[1:] if isinstance(a, str))
    return ""


def type_name(hint) -> str:
    if isinstance(hint, type) and typing.get_origin(hint) is None:
        return hint.__name__
    text = str(hint)
    for prefix in ("typing.", "pathlib.", "hil.config.scenario."):
        text = text.replace(prefix, "")
    return text


def toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else str(value)
    if isinstance(value, (int, str)):
        return json.dumps(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{}" if not value else "{" + ", ".join(f"{k} = {toml_value(v)}" for k, v in value.items()) + "}"
    return str(value)


def field_comments(cls) -> dict[str, str]:
    """Comments of a dataclass's fields: at the end of the field's line, or on the lines above it."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    names = {f.name for f in dataclasses.fields(cls)}
    lines: dict[int, str] = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            lines[tok.start[0]] = tok.string.lstrip("#").strip()
    found: dict[str, str] = {}
    tree = ast.parse(source)
    for node in ast.walk(tree):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and node.target.id in names:
            trailing = [lines[n] for n in range(node.lineno, (node.end_lineno or node.lineno) + 1) if n in lines]
            above: list[str] = []
            n = node.lineno - 1
            src_lines = source.splitlines()
            while n >= 1 and src_lines[n - 1].strip().startswith("#"):
                above.insert(0, lines.get(n, ""))
                n -= 1
            text = " ".join(above + trailing).strip()
            if text:
                found[node.target.id] = text
    return found


def meaning(f: dataclasses.Field, comments: dict[str, str], key: str, shipped: dict[str, str]) -> str:
    for name in ("doc", "help", "meaning"):
        if f.metadata.get(name):
            return str(f.metadata[name])
    own, example = comments.get(f.name, ""), shipped.get(key, "")
    if len(own) > 15 or not example:  # the dataclass's own words, unless they are only a unit
        return own
    return example if not own or example.startswith(own) else f"{own}; {example}"


def shipped_comments(module) -> dict[str, str]:
    """``section.key`` -> the comment at the end of its line, from the shipped scenario files."""
    found: dict[str, str] = {}
    directory = getattr(module, "SCENARIO_DIR", None)
    if directory is None:
        return found
    for path in sorted(directory.glob("*.toml")):
        table = ""
        for tok_line in path.read_text(encoding="utf-8").splitlines():
            line = tok_line.strip()
            if line.startswith("[") and line.endswith("]") and not line.startswith("[["):
                table = line.strip("[]").strip()
                continue
            if "=" not in line or line.startswith("#"):
                continue
            key = line.split("=", 1)[0].strip()
            comment = ""
            for tok in tokenize.generate_tokens(io.StringIO(line + "\n").readline):
                if tok.type == tokenize.COMMENT:
                    comment = tok.string.lstrip("#").strip()
            dotted = f"{table}.{key}" if table else key
            if comment and dotted not in found:
                found[dotted] = comment
    return found


def default_of(f: dataclasses.Field) -> str:
    if f.default is not dataclasses.MISSING:
        value = f.default
    elif f.default_factory is not dataclasses.MISSING:
        value = f.default_factory()
    else:
        return "required"
    if dataclasses.is_dataclass(value):
        return "(table)"
    return f"`{toml_value(value)}`"


def toml_table(prefix: str, name: str, file_keys: dict | None = None) -> str:
    """The TOML key of a field (``arm_bus`` is ``[bus.arm]``: the module's ``FILE_KEYS``, if it has one)."""
    if not prefix:
        if file_keys and name in file_keys:
            return file_keys[name]
        if file_keys is None and name.endswith("_bus"):
            return f"bus.{name[: -len('_bus')]}"
    return f"{prefix}.{name}" if prefix else name


def checks(module) -> dict[str, list[str]]:
    """What is checked of each key when a scenario is loaded, by dotted key."""
    for attr, table in vars(module).items():
        if isinstance(table, dict) and any(w in attr.upper() for w in ("RANGE", "LIMIT", "BOUND")) and \
                table and all(isinstance(k, str) for k in table):
            return {k: [describe_range(v)] for k, v in table.items()}
    validate = getattr(module, "validate", None)
    if validate is None:
        return {}
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(validate)))
    except (OSError, TypeError, SyntaxError):
        return {}
    found: dict[str, list[str]] = {}
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and len(node.args) >= 3):
            continue
        key, what = node.args[1], node.args[2]
        each = ""
        if isinstance(key, ast.Constant) and isinstance(key.value, str):
            dotted = key.value
        elif isinstance(key, ast.JoinedStr) and key.values:
            first = key.values[0]
            if isinstance(first, ast.Constant):  # f"arm.locked.{name}", f"joints.position_limits[{i}]"
                head = str(first.value)
                dotted = head.split("[")[0].rstrip(".")
                each = "each item: " if "[" in head else "each entry: " if head.endswith(".") else ""
            else:  # f"{key}.bitrate": the constant tail, matched by suffix
                dotted = "*" + "".join(v.value for v in key.values if isinstance(v, ast.Constant)).split("[")[0]
        else:
            continue
        if isinstance(what, ast.Constant) and isinstance(what.value, str):
            text = what.value
        elif isinstance(what, ast.JoinedStr):
            text = fstring_text(what, vars(module))
        else:
            continue
        text = each + text
        found.setdefault(dotted, [])
        if text not in found[dotted]:
            found[dotted].append(text)
    return found


def fstring_text(node: ast.JoinedStr, constants: dict | None = None) -> str:
    """An f-string message with its run-time values left out ("needs 1 to 32 node ids, got {n}" is
    "needs 1 to 32 node ids") and the module's constants put in."""
    parts = []
    for v in node.values:
        if isinstance(v, ast.Constant):
            parts.append(str(v.value))
        elif isinstance(v, ast.FormattedValue) and isinstance(v.value, ast.Name) and constants and \
                isinstance(constants.get(v.value.id), (int, float)):
            spec = "".join(str(c.value) for c in getattr(v.format_spec, "values", []) if isinstance(c, ast.Constant))
            parts.append(format(constants[v.value.id], spec))
        else:
            parts.append("…")
    text = "".join(parts)
    for tail in (", got …", " got …"):
        if text.endswith(tail):
            text = text[: -len(tail)]
    if text.startswith("… "):
        text = text[2:]
    return text


def number(x) -> str:
    if isinstance(x, int) and abs(x) < 10_000_000:
        return str(x)
    return f"{x:.3g}" if isinstance(x, int) else f"{x:g}"


def metadata_range(meta) -> str:
    """The range and choices a field's metadata declares (``min``, ``max``, ``min_open``, ``max_open``,
    ``choices``, as ``hil.config.scenario.value`` writes them)."""
    parts = []
    choices = meta.get("choices") or ()
    if choices:
        parts.append("one of " + ", ".join(f"`{toml_value(c)}`" for c in choices))
    lo, hi = meta.get("min"), meta.get("max")
    bounds = []
    if lo is not None:
        bounds.append(f"{'>' if meta.get('min_open') else '>='} {number(lo)}" if isinstance(lo, (int, float)) else f">= {lo}")
    if hi is not None:
        bounds.append(f"{'<' if meta.get('max_open') else '<='} {number(hi)}" if isinstance(hi, (int, float)) else f"<= {hi}")
    if bounds:
        parts.append(" and ".join(bounds))
    return "; ".join(parts)


def describe_range(value) -> str:
    if not isinstance(value, (tuple, list, str)):
        for lo_name, hi_name in (("lo", "hi"), ("min", "max"), ("low", "high"), ("minimum", "maximum")):
            if hasattr(value, lo_name) and hasattr(value, hi_name):
                value = (getattr(value, lo_name), getattr(value, hi_name))
                break
    if isinstance(value, (tuple, list)) and len(value) == 2:
        lo, hi = value
        return f"{'' if lo is None else lo} .. {'' if hi is None else hi}".strip()
    return str(value)


def checks_for(key: str, table: dict[str, list[str]]) -> list[str]:
    out = list(table.get(key, []))
    for pattern, texts in table.items():
        if pattern.startswith("*") and key.endswith(pattern[1:]) and pattern[1:]:
            out += [t for t in texts if t not in out]
    return out


def cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def reference_markdown(module_name: str = MODULE, root_name: str = ROOT) -> str:
    """The reference as Markdown: one section and table per scenario table."""
    module = importlib.import_module(module_name)
    root = getattr(module, root_name)
    table_checks = checks(module)
    shipped = shipped_comments(module)
    file_keys = getattr(module, "FILE_KEYS", None)
    out: list[str] = []
    queue: list[tuple[str, type, str]] = [("", root, "")]  # (TOML table, dataclass, its field's meaning)
    kinds: dict[str, str] = {}
    any_range = bool(table_checks)
    while queue:
        prefix, cls, about = queue.pop(0)
        hints = typing.get_type_hints(cls, include_extras=True)
        comments = field_comments(cls)
        rows, subtables = [], []
        for f in dataclasses.fields(cls):
            if f.name in SKIP:
                continue
            table_cls, kind, hint = unwrap(hints.get(f.name, f.type))
            doc = annotated_doc(hints.get(f.name, f.type))
            if doc:
                comments = {**comments, f.name: doc}
            key = toml_table(prefix, f.name, file_keys)
            if table_cls is not None:
                subtables.append((key, table_cls, kind, meaning(f, comments, key, shipped)))
                continue
            rule = [r for r in [metadata_range(f.metadata)] + checks_for(key, table_checks) if r]
            any_range = any_range or bool(rule)
            unit = str(f.metadata.get("unit") or "")
            rows.append(f"| `{f.name}` | {cell(type_name(hint))} | {cell(default_of(f))} | {cell(unit)} | "
                        f"{cell(meaning(f, comments, key, shipped))} | {cell('; '.join(rule))} |")
        title = (f"`[[{prefix}]]`" if kinds.get(prefix) == "array" else f"`[{prefix}]`") if prefix else "Top level"
        doc = inspect.getdoc(cls) if prefix else ""
        if doc and doc.startswith(f"{cls.__name__}("):  # the dataclass's generated signature, not a docstring
            doc = ""
        out.append(f"## {title}\n")
        if prefix:
            about = re.sub(r"^\[[^]]*\]:\s*", "", about)  # "[bus.arm]: the bus of ..." -> "the bus of ..."
            lead = f"{about[0].upper()}{about[1:]}" if about else ""
            if lead and not lead.endswith("."):
                lead += "."
            out.append(" ".join(filter(None, [
                lead,
                ("An array of tables, each read" if kinds.get(prefix) == "array" else "Read")
                + f" into `{type_name(cls)}`.",
                "Every key has a default; the table may be left out." if all(
                    default_of(f) != "required" for f in dataclasses.fields(cls)) else ""])) + "\n")
        if doc:
            out.append(doc + "\n")
        if rows:
            out.append("| key | type | default | unit | meaning | range and checks |")
            out.append("| --- | --- | --- | --- | --- | --- |")
            out.extend(rows)
            out.append("")
        for key, table_cls, kind, what in subtables:
            kinds[key] = kind
            queue.append((key, table_cls, what))
    if not any_range:
        out.insert(0, "Ranges are checked when a scenario is loaded (`hil.config.scenario.validate`); the "
                      "checks could not be read from the code, so only types and defaults are listed.\n")
    return "\n".join(out)


class ScenarioReference(SphinxDirective):
    has_content = False

    def run(self):
        container = nodes.container()
        self.state.nested_parse(self.parse_text(reference_markdown()), self.content_offset, container)
        return container.children

    def parse_text(self, text: str):
        from docutils.statemachine import StringList

        return StringList(text.splitlines(), source="hil.config.scenario")


def setup(app):
    app.add_directive("scenario-reference", ScenarioReference)
    return {"version": "1", "parallel_read_safe": True, "parallel_write_safe": True}

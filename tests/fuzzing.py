"""Property-based fuzzing of the project's file readers (hypothesis).

A reader is described by a :class:`Reader`: a valid document to start from, the file format it is
written in, the function that reads a file the way the command line does, and the invariants an
accepted document must satisfy. :func:`malformed_files` draws machine-made variants of the document
(tree mutations, then byte mutations of the written file) and :func:`check_file` writes one, reads it
and asserts the contract of every reader:

* accepted: the reader's ``check`` passes on what it returned (finite, rigid, in range: run the
  validated object's invariants, not just "no exception");
* refused: a :class:`~stereo6d.errors.ConfigError` whose message starts with the key (or the file)
  and says what was expected;
* anything else (TypeError, UnicodeDecodeError, RecursionError, a bare ValueError...) fails.

Adding a reader::

    from fuzzing import Reader, fuzz_reader
    MY_READER = Reader("rig_file", base=lambda: {...}, fmt="json", read=load_rig, check=rig_invariants)
    test_rig_file_fuzzed = fuzz_reader(MY_READER, max_examples=60)          # a pytest test function

or add it to a test module's list of readers and call ``check_file(reader, data, tmp_dir)`` from a
``@given(malformed_files(reader))`` test of your own. ``base`` returns a fresh document each call;
``fmt`` is ``"json"`` or ``"toml"`` (a TOML document's root is a table; TOML has no null), or
``"text"`` for a format without a writer here (``base`` returns the text; ``suffix`` names the file).
"""

from __future__ import annotations

import copy
import datetime as dt
import json
import math
import re
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stereo6d.errors import ConfigError


@dataclass(frozen=True)
class Reader:
    """One reader under fuzzing.

    Attributes
    ----------
    name : str
    base : () -> document
        A fresh valid document (parsed JSON/TOML content) to mutate.
    fmt : {"json", "toml", "text"}
        How documents are written to disk (``"text"``: ``base`` returns the file's text, mutated as
        text; give ``suffix``).
    read : (Path) -> Any
        Reads and validates a file, raising ConfigError for a malformed one.
    check : (Any) -> None
        Invariants of what ``read`` returned for an accepted file (raises AssertionError).
    suffix : str
        File name suffix (default: ``"." + fmt``).
    """

    name: str
    base: Callable[[], Any]
    fmt: str
    read: Callable[[Path], Any]
    check: Callable[[Any], None]
    suffix: str = ""

    @property
    def file_suffix(self) -> str:
        return self.suffix or "." + self.fmt


# ------------------------------------------------------------------------------------ serialisers
@dataclass(frozen=True)
class Deep:
    """A value nested ``depth`` levels deep (lists or tables), written without recursion."""

    depth: int
    table: bool = False

    def text(self, fmt: str) -> str:
        if self.table:
            open_, close = ('{"a": ', "}") if fmt == "json" else ("{a = ", "}")
        else:
            open_, close = "[", "]"
        return open_ * self.depth + "1" + close * self.depth


def _toml_string(s: str) -> str:
    out = []
    for ch in s:
        code = ord(ch)
        if ch == '"':
            out.append('\\"')
        elif ch == "\\":
            out.append("\\\\")
        elif code < 0x20 or code == 0x7F or 0xD800 <= code <= 0xDFFF:
            out.append(f"\\u{code:04X}" if code < 0xD800 or code > 0xDFFF else "\\uFFFD")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


_TOML_INT = 2**63 - 1


def _toml_value(x: Any) -> str:
    if isinstance(x, Deep):
        return x.text("toml")
    if isinstance(x, bool):
        return "true" if x else "false"
    if isinstance(x, int):
        return str(max(-_TOML_INT, min(_TOML_INT, x)))
    if isinstance(x, float):
        if math.isnan(x):
            return "nan"
        if math.isinf(x):
            return "inf" if x > 0 else "-inf"
        return repr(x)
    if isinstance(x, str):
        return _toml_string(x)
    if isinstance(x, (dt.datetime, dt.date, dt.time)):
        return x.isoformat()
    if isinstance(x, dict):
        return "{" + ", ".join(f"{_toml_string(str(k))} = {_toml_value(v)}" for k, v in x.items() if v is not None) + "}"
    if isinstance(x, list):
        return "[" + ", ".join(_toml_value(v) for v in x if v is not None) + "]"
    return '"null"'  # TOML has no null


def to_toml(doc: Any) -> str:
    """A TOML text of ``doc`` (each top-level key one line, nested tables inline)."""
    if not isinstance(doc, dict):
        return "value = " + _toml_value(doc) + "\n" if doc is not None else ""
    return "".join(f"{_toml_string(str(k))} = {_toml_value(v)}\n" for k, v in doc.items() if v is not None)


def _json_value(x: Any) -> str:
    if isinstance(x, Deep):
        return x.text("json")
    if isinstance(x, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))}: {_json_value(v)}" for k, v in x.items()) + "}"
    if isinstance(x, list):
        return "[" + ", ".join(_json_value(v) for v in x) + "]"
    if isinstance(x, (dt.datetime, dt.date, dt.time)):
        return json.dumps(x.isoformat())
    return json.dumps(x)  # NaN / Infinity as Python's json writes them


def serialise(doc: Any, fmt: str) -> str:
    return to_toml(doc) if fmt == "toml" else _json_value(doc)


# ------------------------------------------------------------------------------------ strategies
_SPECIAL_FLOATS = [math.nan, math.inf, -math.inf, 1e308, -1e308, 1e300, -0.0, 5e-324, -1.0, 0.0]
_HUGE_INTS = [0, -1, -(2**63), 2**63 - 1, 10**30, -(10**30), 10**400]


def scalars(fmt: str) -> st.SearchStrategy:
    """Any scalar of the format: booleans, integers (huge and negative too), floats (NaN, inf,
    extremes), strings (numeric-looking ones too), null (JSON) or datetimes (TOML)."""
    options = [
        st.booleans(),
        st.integers(-(10**6), 10**6),
        st.sampled_from(_HUGE_INTS if fmt == "json" else _HUGE_INTS[:4]),
        st.floats(allow_nan=True, allow_infinity=True),
        st.sampled_from(_SPECIAL_FLOATS),
        st.text(max_size=12),
        st.sampled_from(["", "1.5", "nan", "inf", "-1", "true", "1e999", "abc", "eye_in_hand_mono", "a/b", "..", "0x10"]),
    ]
    if fmt == "json":
        options.append(st.none())
    else:
        options.append(st.sampled_from([dt.datetime(1979, 5, 27, 7, 32), dt.date(1979, 5, 27), dt.time(7, 32)]))
    return st.one_of(*options)


def values(fmt: str) -> st.SearchStrategy:
    """Any value: scalars, lists (ragged too), tables, deeply nested ones."""
    leaf = scalars(fmt)
    nested = st.recursive(leaf, lambda inner: st.one_of(st.lists(inner, max_size=5),
                                                         st.dictionaries(st.text(max_size=6), inner, max_size=4)),
                          max_leaves=12)
    deep = st.builds(Deep, st.sampled_from([40, 200, 1500, 5000]), st.booleans())
    return st.one_of(nested, deep)


def _paths(doc: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix]
    stack = [(doc, prefix)]
    while stack:
        node, path = stack.pop()
        items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
        for k, v in items:
            out.append(path + (k,))
            stack.append((v, path + (k,)))
    return out


def _get(doc: Any, path: tuple) -> Any:
    for k in path:
        doc = doc[k]
    return doc


def _set(doc: Any, path: tuple, value: Any) -> Any:
    if not path:
        return value
    _get(doc, path[:-1])[path[-1]] = value
    return doc


_OPS = ("replace", "replace", "number", "delete", "extra", "wrap", "unwrap", "ragged", "duplicate", "deep")


@st.composite
def mutated_documents(draw, base: Any, fmt: str, max_mutations: int = 3) -> Any:
    """``base`` with 1 to ``max_mutations`` tree mutations: a node replaced by any other value or type,
    a number made NaN/inf/huge/negative/a string, a key or element deleted, an extra key, a node
    wrapped in a list or unwrapped (wrong shapes), a list made ragged, an element duplicated, a
    node nested thousands of levels deep."""
    doc = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, max_mutations))):
        paths = _paths(doc)
        path = draw(st.sampled_from(paths))
        node = _get(doc, path)
        op = draw(st.sampled_from(_OPS))
        parent = _get(doc, path[:-1]) if path else None
        if op == "replace":
            doc = _set(doc, path, draw(values(fmt)))
        elif op == "number":
            if isinstance(node, (int, float)) and not isinstance(node, bool):
                new = draw(st.sampled_from([-node, node * 1e300 if isinstance(node, float) else node * 10**20, math.nan,
                                            math.inf, -math.inf, 0, str(node), [node], True]))
            else:
                new = draw(st.sampled_from(_SPECIAL_FLOATS + [10**30]))
            doc = _set(doc, path, new)
        elif op == "delete" and path:
            del parent[path[-1]]
        elif op == "extra" and isinstance(node, dict):
            node[draw(st.text(max_size=8))] = draw(scalars(fmt))
        elif op == "wrap":
            doc = _set(doc, path, [node])
        elif op == "unwrap" and isinstance(node, list) and node:
            doc = _set(doc, path, node[0])
        elif op == "ragged" and isinstance(node, list):
            if node and draw(st.booleans()):
                node.pop(draw(st.integers(0, len(node) - 1)))
            else:
                node.append(copy.deepcopy(node[-1]) if node and draw(st.booleans()) else draw(scalars(fmt)))
        elif op == "duplicate" and isinstance(parent, list):
            parent.append(copy.deepcopy(node))
        elif op == "deep":
            doc = _set(doc, path, Deep(draw(st.sampled_from([50, 900, 3000, 20000])), draw(st.booleans())))
    return doc


_BAD_BYTES = [b"\xff", b"\xfe", b"\x80", b"\xc3\x28", b"\xed\xa0\x80", b"\x00", b"\xf8\x88\x80\x80\x80"]


@st.composite
def byte_mutations(draw, text: str) -> bytes:
    """The bytes of ``text``, possibly re-encoded (UTF-16 with BOM, UTF-16LE without, UTF-32, UTF-8
    with BOM, Latin-1) and possibly broken: stray leading bytes, a non-UTF-8 byte inserted, a byte
    replaced, truncated, empty."""
    encoding = draw(st.sampled_from(["utf-8"] * 4 + ["utf-16", "utf-16-le", "utf-32", "utf-8-sig", "latin-1"]))
    try:
        data = text.encode(encoding)
    except UnicodeEncodeError:
        data = text.encode("utf-8")
    op = draw(st.sampled_from(["none", "none", "lead", "insert", "replace", "truncate", "empty"]))
    if op == "lead":
        data = draw(st.one_of(st.sampled_from(_BAD_BYTES + [b"\xef\xbb\xbf", b"\xef\xbb\xbf\xef\xbb\xbf", b" \n"]),
                              st.binary(min_size=1, max_size=4))) + data
    elif op == "insert" and data:
        i = draw(st.integers(0, len(data)))
        data = data[:i] + draw(st.sampled_from(_BAD_BYTES)) + data[i:]
    elif op == "replace" and data:
        i = draw(st.integers(0, len(data) - 1))
        data = data[:i] + bytes([draw(st.integers(0, 255))]) + data[i + 1:]
    elif op == "truncate" and data:
        data = data[: draw(st.integers(0, len(data) - 1))]
    elif op == "empty":
        data = b""
    return data


_TOKEN = re.compile(r"-?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?|[A-Za-z_][A-Za-z0-9_]*")
_TOKENS = ["nan", ".nan", ".inf", "-.inf", "inf", "1e999", "-1", "0", "1e308", "99999999999999999999999", "abc", "",
           "[ 1, 2 ]", "{ a: 1 }", '"800"', "true", "0x10"]


@st.composite
def mutated_texts(draw, text: str, max_mutations: int = 3) -> str:
    """``text`` (a format without a tree writer here, e.g. OpenCV FileStorage YAML/XML) with 1 to
    ``max_mutations`` edits: a number or word replaced by another token (NaN, inf, huge, negative,
    a string, a list), a line deleted, duplicated or moved, a token nested deep."""
    for _ in range(draw(st.integers(1, max_mutations))):
        lines = text.split("\n")
        op = draw(st.sampled_from(["token", "token", "token", "delete", "duplicate", "move", "deep"]))
        tokens = list(_TOKEN.finditer(text))
        if op in ("token", "deep") and tokens:
            m = draw(st.sampled_from(tokens))
            new = draw(st.sampled_from(_TOKENS)) if op == "token" else "[" * 5000 + m.group() + "]" * 5000
            text = text[:m.start()] + new + text[m.end():]
        elif op == "delete" and len(lines) > 1:
            del lines[draw(st.integers(0, len(lines) - 1))]
            text = "\n".join(lines)
        elif op == "duplicate":
            i = draw(st.integers(0, len(lines) - 1))
            lines.insert(i, lines[i])
            text = "\n".join(lines)
        elif op == "move" and len(lines) > 1:
            line = lines.pop(draw(st.integers(0, len(lines) - 1)))
            lines.insert(draw(st.integers(0, len(lines))), line)
            text = "\n".join(lines)
    return text


@st.composite
def malformed_files(draw, reader: Reader) -> bytes:
    """File contents for ``reader``: its base document with tree mutations (usually), written in its
    format (``"text"``: the base is the file's text, mutated as text), then byte mutations
    (sometimes)."""
    base = reader.base()
    if reader.fmt == "text":
        text = draw(mutated_texts(base)) if draw(st.integers(0, 4)) else base
    else:
        doc = draw(mutated_documents(base, reader.fmt)) if draw(st.integers(0, 4)) else base
        text = serialise(doc, reader.fmt)
    return draw(byte_mutations(text)) if draw(st.integers(0, 2)) == 0 else text.encode()


# ------------------------------------------------------------------------------------ the contract
#: A refusal names the key or file first, then says what was expected.
_NAMED = re.compile(r"^[^\s:][^\n]*?: ")


def assert_clean_refusal(exc: ConfigError) -> None:
    """The message names the key (or file) first and says what was expected and what was found."""
    msg = str(exc)
    assert _NAMED.match(msg), f"refusal does not start with a key or file: {msg!r}"
    assert "expected" in msg, f"refusal does not say what was expected: {msg!r}"
    assert "\n" not in msg and len(msg) < 2000, f"refusal is not one short line: {msg[:300]!r}"


def check_file(reader: Reader, data: bytes, tmp_dir: Path) -> str:
    """Write ``data`` as a file of ``reader``, read it, and assert the contract (module docstring).

    Returns ``"accepted"`` or ``"refused"``.
    """
    path = Path(tmp_dir) / f"doc{reader.file_suffix}"
    path.write_bytes(data)
    try:
        obj = reader.read(path)
    except ConfigError as exc:
        assert_clean_refusal(exc)
        return "refused"
    reader.check(obj)
    return "accepted"


#: Settings of the default run: a fixed budget of examples, the same examples on every run (a
#: failure in CI is a regression, never a lucky draw); the slow run draws fresh ones.
DEFAULT_RUN = dict(derandomize=True, database=None, deadline=None,
                   suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much])
SLOW_RUN = dict(DEFAULT_RUN, derandomize=False)


def fuzz_reader(reader: Reader, *, max_examples: int, slow: bool = False) -> Callable:
    """A test function fuzzing ``reader`` with ``max_examples`` drawn files (a fixed budget):
    derandomized in the default run, fresh draws when ``slow``."""

    @settings(max_examples=max_examples, **(SLOW_RUN if slow else DEFAULT_RUN))
    @given(data=malformed_files(reader))
    def test(data: bytes) -> None:
        with tempfile.TemporaryDirectory() as tmp:
            check_file(reader, data, Path(tmp))

    test.__name__ = f"test_{reader.name}_fuzzed"
    return test


def all_finite_numbers(x: Any, where: str = "") -> None:
    """Assert every number inside ``x`` (nested dicts, lists, arrays) is finite."""
    import numpy as np

    stack = [(x, where)]
    while stack:
        node, name = stack.pop()
        if isinstance(node, dict):
            stack.extend((v, f"{name}.{k}") for k, v in node.items())
        elif isinstance(node, (list, tuple)):
            stack.extend((v, f"{name}[{i}]") for i, v in enumerate(node))
        elif isinstance(node, np.ndarray):
            assert node.dtype.kind not in "fc" or np.isfinite(node).all(), f"{name}: non-finite array accepted"
        elif isinstance(node, float):
            assert math.isfinite(node), f"{name}: non-finite number {node} accepted"

"""The I++ DME line codec (VDMA 8722, spec 1.4.3): tags, commands, the `& # % !` responses, Error(...) and points.

Shared by the I++ client (drivers/cmm/ipp_client.py) and the simulated I++ server (sim_backend/ipp_server.py);
each side is tested against lines written by hand from the specification and the NIST I++ test suite
(tests/cmm/fixtures/). See docs/ipp-dme.md.

A line is printable ASCII (32..126) ending in CR LF. A command is `TAG METHOD(ARGS)`: TAG is five digits
00001..99999, or E0001..E9999 for the fast-queue methods (those ending in E). A response is `TAG K` or
`TAG K BODY`, K in column 7: `&` acknowledged, `#` data, `%` transaction complete, `!` error; `E0000` tags
what the server sends on its own. Bodies are comma-separated values: numbers, "strings", names and calls
such as `X(75.00010)`, `IJK(0, 0, 1)`, `Error(2, 1006, "PtMeas", "Surface not found")`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

DEFAULT_PORT = 1294
EVENT_TAG = "E0000"  # the tag of what the server sends unasked
ACK, DATA, DONE, ERROR = "&", "#", "%", "!"
KINDS = (ACK, DATA, DONE, ERROR)
FAST_QUEUE = frozenset({"AbortE", "GetErrStatusE", "GetPropE", "SetPropE"})  # answered out of turn, E-tags
MAX_LINE = 65536  # a longer line is refused before it is parsed

# number -> (severity, text), as in the specification's error table (and the NIST suite's errorResponses.res)
ERRORS: dict[str, tuple[int, str]] = {
    "0000": (0, "Buffer full"), "0001": (2, "Illegal tag"), "0002": (2, "No space at pos. 6"),
    "0006": (2, "Transaction aborted (Use ClearAllErrors to Continue)"), "0007": (3, "Illegal character"),
    "0008": (3, "Protocol error"), "0500": (3, "Emergency stop"), "0501": (3, "Unsupported command"),
    "0502": (3, "Incorrect arguments"), "0503": (9, "Controller communications failure"),
    "0504": (1, "Argument out of range"), "0505": (3, "Argument not recognized"),
    "0506": (3, "Argument not supported"), "0507": (3, "Illegal command"), "0508": (3, "Bad context"),
    "0509": (3, "Bad argument"), "0510": (3, "Bad property"), "0511": (3, "Error processing method"),
    "0514": (2, "Use ClearAllErrors to continue"), "1000": (3, "Machine in error state"),
    "1001": (2, "Illegal touch"), "1003": (2, "No touch"), "1005": (3, "Error during home"),
    "1006": (2, "Surface not found"), "1008": (3, "Target position out of machine volume"),
    "1010": (2, "Vector has no norm"), "1502": (3, "Tool not found"), "1503": (3, "Tool not defined"),
    "2000": (3, "Tool not calibrated"), "2001": (2, "Head error excessive force"), "2504": (3, "Collision"),
}
SEVERITIES = (0, 1, 2, 3, 9)
POINT_KEYS = {"X": 1, "Y": 1, "Z": 1, "R": 1, "ER": 1, "IJK": 3, "Tool.A": 1, "Tool.B": 1, "Tool.C": 1}

_TAG = re.compile(r"^(\d{5}|E\d{4})$")
_TOKEN = re.compile(r"""\s*(?:(?P<str>"[^"]*")|(?P<num>[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)(?![\w.])"""
                    r"""|(?P<name>[A-Za-z][A-Za-z0-9_]*(?:\.[A-Za-z][A-Za-z0-9_]*)*)(?![\w.])|(?P<punct>[(),]))""")


class IppLineError(ValueError):
    """A line that the protocol does not allow; `reason` says which rule, `line` is the text that broke it."""

    def __init__(self, reason: str, message: str, line: str = "") -> None:
        self.reason = reason
        self.line = line
        super().__init__(message)


REASONS = ("character", "tag", "space", "kind", "syntax")  # -> error numbers 0007, 0001, 0002, 0008, 0008


@dataclass(frozen=True)
class Number:
    """A number as written on the wire (the text keeps leading zeros: error numbers are four digits)."""

    text: str

    @property
    def value(self) -> float:
        """The number's value."""
        return float(self.text)


@dataclass(frozen=True)
class Text:
    """A quoted string, without its quotes."""

    value: str


@dataclass(frozen=True)
class Call:
    """`Name(args)`; args None for a bare name (`MachineCsy`)."""

    name: str
    args: tuple[Value, ...] | None = None


Value = Number | Text | Call


@dataclass(frozen=True)
class Response:
    """One response line: tag, kind (& # % !) and the body after the kind (empty for & and %)."""

    tag: str
    kind: str
    body: str = ""


@dataclass(frozen=True)
class Command:
    """One command line: tag, method name and its arguments."""

    tag: str
    name: str
    args: tuple[Value, ...]


@dataclass(frozen=True)
class ServerError:
    """The body of `Error(severity, number, method, text)`; severity 0 info .. 9 fatal, number four digits."""

    severity: int
    number: str
    method: str
    text: str

    def describe(self) -> str:
        """One line: severity, number, method and text."""
        return f"I++ error {self.number} (severity {self.severity}) in {self.method}: {self.text}"


# --- lines ----------------------------------------------------------------------------------------------------


def _text_of(line: bytes) -> str:
    """The line without CR LF; IppLineError('character') if it is not printable ASCII ending in CR LF."""
    shown = line.decode("ascii", "backslashreplace")
    if not line.endswith(b"\r\n"):
        raise IppLineError("character", f"line does not end in CR LF: {shown!r}", shown)
    raw = line[:-2]
    if any(not 32 <= b <= 126 for b in raw):
        raise IppLineError("character", f"character outside ASCII 32..126 (or a bare CR/LF) in {shown!r}", shown)
    return raw.decode("ascii")


def _check_tag(tag: str, text: str) -> None:
    if not _TAG.match(tag):
        raise IppLineError("tag", f"illegal tag {tag!r} (five digits, or E and four digits) in {text!r}", text)


def parse_response(line: bytes) -> Response:
    """A response line (CR LF included); IppLineError naming the broken rule and quoting the line."""
    text = _text_of(line)
    _check_tag(text[:5], text)
    if text[5:6] != " ":
        raise IppLineError("space", f"no space at position 6 in {text!r}", text)
    kind = text[6:7]
    if kind not in KINDS:
        raise IppLineError("kind", f"column 7 holds {kind!r}, not one of & # % ! in {text!r}", text)
    if kind in (ACK, DONE):
        if len(text) != 7:
            raise IppLineError("syntax", f"'{kind}' takes nothing after it: {text!r}", text)
        return Response(text[:5], kind)
    if text[7:8] != " " or not text[8:].strip():
        raise IppLineError("syntax", f"'{kind}' needs a space and a body after it: {text!r}", text)
    return Response(text[:5], kind, text[8:])


def format_response(tag: str, kind: str, body: str = "") -> bytes:
    """One response line with CR LF (the server's side)."""
    _check_tag(tag, tag)
    if kind not in KINDS or (kind in (ACK, DONE)) == bool(body):
        raise ValueError(f"response kind {kind!r} with body {body!r} is not a valid response")
    return _ascii(f"{tag} {kind}" + (f" {body}" if body else ""))


def format_command(tag: str, call: str) -> bytes:
    """One command line with CR LF; ValueError if the tag does not fit the method (E-tags: fast queue only)."""
    _check_tag(tag, tag)
    name = call.split("(", 1)[0]
    if tag.startswith("E") != (name in FAST_QUEUE) or tag == EVENT_TAG:
        raise ValueError(f"tag {tag} does not fit {name}: E-tags (not E0000) go to the fast-queue methods "
                         f"{', '.join(sorted(FAST_QUEUE))} only, and those take nothing else")
    return _ascii(f"{tag} {call}")


def parse_command(line: bytes) -> Command:
    """A command line (CR LF included): tag, method and arguments; IppLineError naming the broken rule."""
    text = _text_of(line)
    _check_tag(text[:5], text)
    if text[5:6] != " ":
        raise IppLineError("space", f"no space at position 6 in {text!r}", text)
    items = parse_items(text[6:], text)
    if len(items) != 1 or not isinstance(items[0], Call) or items[0].args is None:
        raise IppLineError("syntax", f"a command is one Method(arguments): {text!r}", text)
    return Command(text[:5], items[0].name, items[0].args)


def _ascii(text: str) -> bytes:
    data = text.encode("ascii", "strict")
    if any(not 32 <= b <= 126 for b in data):
        raise ValueError(f"{text!r} holds a character outside ASCII 32..126")
    return data + b"\r\n"


# --- bodies ---------------------------------------------------------------------------------------------------


def parse_items(body: str, line: str = "") -> list[Value]:
    """The comma-separated values of a body; IppLineError('syntax') quoting `line` (or the body)."""
    quoted = line or body
    tokens: list[tuple[str, str]] = []
    pos = 0
    while pos < len(body):
        if not body[pos:].strip():
            break
        match = _TOKEN.match(body, pos)
        if match is None or match.end() == pos:
            raise IppLineError("syntax", f"cannot read {body[pos:pos + 20]!r} in {quoted!r}", quoted)
        kind = match.lastgroup or ""
        tokens.append((kind, match.group(kind)))
        pos = match.end()
    values, end = _values(tokens, 0, quoted)
    if end != len(tokens):
        raise IppLineError("syntax", f"unexpected {tokens[end][1]!r} in {quoted!r}", quoted)
    return values


def _values(tokens: list[tuple[str, str]], k: int, quoted: str) -> tuple[list[Value], int]:
    values: list[Value] = []
    while True:
        value, k = _value(tokens, k, quoted)
        values.append(value)
        if k < len(tokens) and tokens[k] == ("punct", ","):
            k += 1
            continue
        return values, k


def _value(tokens: list[tuple[str, str]], k: int, quoted: str) -> tuple[Value, int]:
    if k >= len(tokens):
        raise IppLineError("syntax", f"a value is missing at the end of {quoted!r}", quoted)
    kind, text = tokens[k]
    if kind == "str":
        return Text(text[1:-1]), k + 1
    if kind == "num":
        return _number(text, quoted), k + 1
    if kind != "name":
        raise IppLineError("syntax", f"unexpected {text!r} in {quoted!r}", quoted)
    if k + 1 >= len(tokens) or tokens[k + 1] != ("punct", "("):
        return Call(text), k + 1
    k += 2
    if k < len(tokens) and tokens[k] == ("punct", ")"):
        return Call(text, ()), k + 1
    args, k = _values(tokens, k, quoted)
    if k >= len(tokens) or tokens[k] != ("punct", ")"):
        raise IppLineError("syntax", f"{text}( is not closed in {quoted!r}", quoted)
    return Call(text, tuple(args)), k + 1


def _number(text: str, quoted: str) -> Number:
    mantissa, _, exponent = text.lower().lstrip("+-").partition("e")
    if sum(c.isdigit() for c in mantissa) > 16 or len(exponent.lstrip("+-")) > 3 or not math.isfinite(float(text)):
        raise IppLineError("syntax", f"number {text!r} has more than 16 digits or a 4-digit exponent in {quoted!r}",
                           quoted)
    return Number(text)


def parse_error(body: str, line: str = "") -> ServerError:
    """The ServerError of an `!` body `Error(severity, number, "method", "text")`; IppLineError otherwise."""
    quoted = line or body
    items = parse_items(body, quoted)
    call = items[0] if len(items) == 1 else None
    if not isinstance(call, Call) or call.name != "Error" or call.args is None or len(call.args) != 4:
        raise IppLineError("syntax", f"an error body is Error(severity, number, method, text): {quoted!r}", quoted)
    severity, number, method, text = call.args
    if not (isinstance(severity, Number) and severity.text in {str(s) for s in SEVERITIES}):
        raise IppLineError("syntax", f"severity is one digit of 0 1 2 3 9 in {quoted!r}", quoted)
    if not (isinstance(number, Number) and re.fullmatch(r"\d{4}", number.text)):
        raise IppLineError("syntax", f"the error number is four digits in {quoted!r}", quoted)
    if not (isinstance(method, Text) and isinstance(text, Text)):
        raise IppLineError("syntax", f"method and text of an error are quoted strings in {quoted!r}", quoted)
    return ServerError(int(severity.text), number.text, method.value, text.value)


def parse_point(body: str, line: str = "") -> dict[str, tuple[float, ...]]:
    """The values of a PtMeas report `X(..), Y(..), Z(..), IJK(.., .., ..), ER(..)` by key; each key once."""
    quoted = line or body
    out: dict[str, tuple[float, ...]] = {}
    for item in parse_items(body, quoted):
        if not isinstance(item, Call) or item.name not in POINT_KEYS or item.args is None:
            raise IppLineError("syntax", f"{item!r} is not a point value ({', '.join(POINT_KEYS)}) in {quoted!r}",
                               quoted)
        if item.name in out:
            raise IppLineError("syntax", f"{item.name} given twice in {quoted!r}", quoted)
        if len(item.args) != POINT_KEYS[item.name] or not all(isinstance(a, Number) for a in item.args):
            raise IppLineError("syntax", f"{item.name} takes {POINT_KEYS[item.name]} number(s) in {quoted!r}",
                               quoted)
        out[item.name] = tuple(a.value for a in item.args if isinstance(a, Number))
    return out


def format_error(error: ServerError) -> str:
    """The body `Error(severity, number, "method", "text")` of an `!` line."""
    return f"Error({error.severity}, {error.number}, {quote(error.method)}, {quote(error.text)})"


def standard_error(number: str, method: str) -> ServerError:
    """The specification's error `number` (severity and text from its table) raised by `method`."""
    severity, text = ERRORS[number]
    return ServerError(severity, number, method, text)


# --- writing commands -----------------------------------------------------------------------------------------


def number(value: float) -> str:
    """A number for the wire, 6 decimals (below 1 nm in mm); ValueError if not finite."""
    if not math.isfinite(value):
        raise ValueError(f"{value} is not a finite number")
    text = f"{value:.6f}"
    return "0.000000" if text == "-0.000000" else text


def quote(text: str) -> str:
    """A quoted string; ValueError for a quote or a non-printable character in it."""
    if '"' in text or any(not 32 <= ord(c) <= 126 for c in text):
        raise ValueError(f"{text!r} cannot be sent as an I++ string")
    return f'"{text}"'


def method(name: str, args: Iterable[str] = ()) -> str:
    """`Name(arg, arg, ...)` from arguments already written for the wire."""
    return f"{name}({', '.join(args)})"


def xyz_args(point: ArrayLike) -> list[str]:
    """`X(x)`, `Y(y)`, `Z(z)` of a point in mm."""
    return [f"{axis}({number(float(v))})" for axis, v in zip("XYZ", _three(point), strict=True)]


def pt_meas(point: ArrayLike, normal: ArrayLike) -> str:
    """`PtMeas(X(), Y(), Z(), IJK())`: probe the nominal surface `point` (mm) along its outward `normal`."""
    return method("PtMeas", [*xyz_args(point), f"IJK({', '.join(number(float(v)) for v in _three(normal))})"])


def go_to(point: ArrayLike) -> str:
    """`GoTo(X(), Y(), Z())` to a point in mm."""
    return method("GoTo", xyz_args(point))


def set_prop(path: str, value: float) -> str:
    """`SetProp(path(value))`, e.g. Tool.PtMeasPar.Search."""
    return method("SetProp", [f"{path}({number(value)})"])


def _three(values: ArrayLike) -> list[float]:
    flat = np.asarray(values, dtype=np.float64).reshape(-1)
    if flat.shape != (3,):
        raise ValueError(f"a point or direction has three components, got {flat.tolist()}")
    return [float(v) for v in flat]

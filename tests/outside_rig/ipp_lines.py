"""I++ DME lines for the outside rig's server, written from the specification (1.4.3) and its transcripts.

A command is `TAG Method(args)`: five digits, or E and four digits for the fast-queue methods, then a space at
position 6; printable ASCII, CR LF. An argument is a number, a "string", a name, or a call such as X(75.0),
IJK(-1, 0, 0), Tool.PtMeasPar.Approach(10) or X() (an empty one, as OnPtMeasReport takes them).
A response is `TAG &`, `TAG # data`, `TAG %`, or `TAG ! Error(severity, number, "method", "text")`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

ERRORS = {  # number: (severity, text), as the specification's table
    "0001": (2, "Illegal tag"), "0002": (2, "No space at pos. 6"), "0007": (3, "Illegal character"),
    "0008": (3, "Protocol error"), "0501": (3, "Unsupported command"), "0502": (3, "Incorrect arguments"),
    "0508": (3, "Bad context"), "0509": (3, "Bad argument"), "0514": (2, "Use ClearAllErrors to continue"),
    "1006": (2, "Surface not found"), "1008": (3, "Target position out of machine volume"),
    "1010": (2, "Vector has no norm"), "1502": (3, "Tool not found"), "2504": (3, "Collision"),
}
_TOKEN = re.compile(r'\s*(?:("[^"]*")|([+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)|([A-Za-z][\w.]*)|([(),]))')


class LineError(Exception):
    """A line the protocol does not allow: the error number that answers it."""

    def __init__(self, number: str, why: str) -> None:
        self.number = number
        super().__init__(why)


class IppError(Exception):
    """A method's failure: `Error(severity, number, method, text)` from the table."""

    def __init__(self, number: str, method: str) -> None:
        self.number, self.method = number, method
        self.severity, self.text = ERRORS[number]
        super().__init__(f"{number} {self.text}")

    def body(self) -> str:
        return f'Error({self.severity}, {self.number}, "{self.method}", "{self.text}")'


@dataclass
class Call:
    """`name(args)`; args None for a bare name."""

    name: str
    args: list[Call | float | str] | None = field(default=None)

    def numbers(self) -> list[float]:
        """The arguments, every one a number; IppError 0502 otherwise."""
        if self.args is None or not all(isinstance(a, float) for a in self.args):
            raise IppError("0502", self.name)
        return [a for a in self.args if isinstance(a, float)]


def parse_args(text: str) -> list[Call | float | str]:
    """The comma-separated values of `text`; LineError 0008 when they do not parse."""
    tokens, at = [], 0
    while at < len(text.rstrip()):
        match = _TOKEN.match(text, at)
        if match is None or match.end() == at:
            raise LineError("0008", f"cannot read {text[at:]!r}")
        tokens.append(match)
        at = match.end()
    values, k = _values(tokens, 0)
    if k != len(tokens):
        raise LineError("0008", f"unbalanced {text!r}")
    return values


def _values(tokens: list[re.Match[str]], k: int) -> tuple[list[Call | float | str], int]:
    values: list[Call | float | str] = []
    while k < len(tokens) and tokens[k].group(4) != ")":
        if values:
            if tokens[k].group(4) != ",":
                raise LineError("0008", "a comma between values")
            k += 1
        quoted, number, name = tokens[k].group(1, 2, 3)
        k += 1
        if quoted is not None:
            values.append(quoted[1:-1])
        elif number is not None:
            values.append(float(number))
        elif name is not None:
            if k < len(tokens) and tokens[k].group(4) == "(":
                args, k = _values(tokens, k + 1)
                if k >= len(tokens) or tokens[k].group(4) != ")":
                    raise LineError("0008", "a ( without its )")
                values.append(Call(name, args))
                k += 1
            else:
                values.append(Call(name))
        else:
            raise LineError("0008", "a value expected")
    return values, k


def parse_command(line: bytes) -> tuple[str, Call]:
    """(tag, method call) of one received line, CR LF included; LineError with the number that answers it."""
    if not line.endswith(b"\r\n") or b"\r" in line[:-2] or any(not 32 <= b <= 126 for b in line[:-2]):
        raise LineError("0007", "printable ASCII ending in CR LF")
    text = line[:-2].decode("ascii")
    tag = text[:5]
    if not re.fullmatch(r"\d{5}|E\d{4}", tag) or tag in ("00000", "E0000"):
        raise LineError("0001", f"tag {tag!r}")
    if text[5:6] != " ":
        raise LineError("0002", "a space at position 6")
    items = parse_args(text[6:])
    if len(items) != 1 or not isinstance(items[0], Call) or items[0].args is None:
        raise LineError("0008", f"one Method(arguments): {text!r}")
    return tag, items[0]


def response(tag: str, kind: str, body: str = "") -> bytes:
    """One response line with CR LF."""
    return f"{tag} {kind}{' ' + body if body else ''}\r\n".encode("ascii")


def number(value: float) -> str:
    return f"{value:.5f}"

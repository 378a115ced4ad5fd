"""The I++ DME line codec against the literal lines of the NIST I++ test suite and the specification."""

from __future__ import annotations

import pytest

from drivers.cmm import ipp_protocol as proto
from tests.cmm.wire import fixture_lines

RESPONSE_FILES = ("simple.res", "PtMeas.res", "EnumTools.res", "GetErrStatusE.res", "Error.res",
                  "errorResponses.res", "numbersResOK.res")


@pytest.mark.parametrize("name", RESPONSE_FILES)
def test_every_response_of_the_suite_parses(name: str) -> None:
    lines = fixture_lines(name)
    assert lines
    for line in lines:
        response = proto.parse_response(line)
        assert line.decode("ascii").startswith(f"{response.tag} {response.kind}")
        if response.kind in (proto.DATA, proto.ERROR):
            assert proto.parse_items(response.body)
        if response.kind == proto.ERROR:
            proto.parse_error(response.body)


def test_the_error_table_agrees_with_the_suite() -> None:
    seen = 0
    for line in fixture_lines("errorResponses.res"):
        error = proto.parse_error(proto.parse_response(line).body)
        assert error.method == "cause"
        if error.number in proto.ERRORS:
            assert proto.ERRORS[error.number][0] == error.severity, error.number
            assert proto.ERRORS[error.number][1].lower() == error.text.lower(), error.number
            seen += 1
    assert seen == len(proto.ERRORS)  # every error we use is one of the suite's, with its severity and text
    error = proto.parse_error(proto.parse_response(fixture_lines("Error.res")[7]).body)
    assert error == proto.ServerError(3, "1008", "DoGoTo", "Target position out of machine volume")


def test_numbers_of_the_suite_keep_their_value_and_text() -> None:
    for line in fixture_lines("numbersResOK.res"):
        body = proto.parse_response(line).body
        (value,) = proto.parse_items(body)
        assert isinstance(value, proto.Number)
        assert value.text == body and value.value == float(body)


def test_points_of_the_suite() -> None:
    lines = {proto.parse_response(x).tag: proto.parse_response(x) for x in fixture_lines("PtMeas.res")
             if proto.parse_response(x).kind == proto.DATA}
    assert proto.parse_point(lines["00090"].body) == {"X": (1.33,), "Y": (-26.0,), "Z": (30.998,),
                                                      "IJK": (0.0, 0.0, 1.0)}
    assert proto.parse_point(lines["00130"].body)["ER"] == (4.0,)
    assert proto.parse_point(lines["00130"].body)["Z"] == (0.1947,)
    assert proto.parse_point(lines["00190"].body) == {"X": (-26.0,), "Tool.A": (90.0,), "ER": (4.0,)}
    simple = {r.tag: r for r in map(proto.parse_response, fixture_lines("simple.res")) if r.kind == proto.DATA}
    assert proto.parse_point(simple["00210"].body) == {"R": (0.0,), "X": (50.0,), "Y": (25.0,), "Z": (40.0,)}


@pytest.mark.parametrize("name", ["simple.prg", "PtMeas.prg", "GetErrStatusE.prg"])
def test_every_command_of_the_suite_parses(name: str) -> None:
    for line in fixture_lines(name):
        command = proto.parse_command(line)
        assert command.tag.startswith("E") == (command.name in proto.FAST_QUEUE)


def test_our_commands_are_the_suites_commands() -> None:
    spec = {proto.parse_command(x).tag: x for x in fixture_lines("simple.prg")}
    assert proto.format_command("00010", "StartSession()") == spec["00010"]
    assert proto.format_command("09999", "EndSession()") == spec["09999"]
    ours = proto.format_command("00180", proto.pt_meas([75.0, 50.0, 40.0], [-1.0, 0.0, 0.0]))
    assert ours == b"00180 PtMeas(X(75.000000), Y(50.000000), Z(40.000000), IJK(-1.000000, 0.000000, 0.000000))\r\n"
    assert _values(proto.parse_command(ours)) == _values(proto.parse_command(spec["00180"]))
    assert _values(proto.parse_command(proto.format_command("00170", proto.go_to([50, 50, 40])))) == _values(
        proto.parse_command(spec["00170"]))
    assert proto.format_command("00090", proto.set_prop("Tool.PtMeasPar.Search", 10)) == \
        b"00090 SetProp(Tool.PtMeasPar.Search(10.000000))\r\n"
    assert proto.format_command("E0010", "GetErrStatusE()") == fixture_lines("GetErrStatusE.prg")[1]
    assert proto.format_command("00060", proto.method("ChangeTool", [proto.quote("RefTool")])) == spec["00060"]


def _values(command: proto.Command) -> list[tuple[str, list[float]]]:
    return [(a.name, [float(n.text) for n in a.args or () if isinstance(n, proto.Number)])
            for a in command.args if isinstance(a, proto.Call)]


def test_tags_fit_their_queue() -> None:
    with pytest.raises(ValueError, match="fast-queue"):
        proto.format_command("E0001", "IsHomed()")
    with pytest.raises(ValueError, match="fast-queue"):
        proto.format_command("00001", "GetErrStatusE()")
    with pytest.raises(ValueError, match="fast-queue"):
        proto.format_command("E0000", "AbortE()")  # the server's own tag
    for bad in ("0001", "000001", "A0001", "E00001"):
        with pytest.raises(proto.IppLineError):
            proto.format_command(bad, "IsHomed()")


BAD_LINES = {
    b"00010 &\n": "character",  # a bare LF
    b"00010 &\r": "character",
    b"00010 # X(1)\rY(2)\r\n": "character",
    b"00010 # \"\xe9\"\r\n": "character",
    b"00010 #\tX(1)\r\n": "character",
}


def test_the_suites_malformed_responses_are_refused() -> None:
    refused = 0
    for line in fixture_lines("parserResErrors-subset.res"):
        with pytest.raises(proto.IppLineError) as err:
            response = proto.parse_response(line)
            if response.kind == proto.ERROR:
                proto.parse_error(response.body)
            else:
                proto.parse_point(response.body) if response.body.lstrip().startswith(("X", "IJK")) else \
                    proto.parse_items(response.body)
        assert err.value.reason in proto.REASONS and err.value.line
        refused += 1
    assert refused == 24
    for raw, reason in BAD_LINES.items():
        with pytest.raises(proto.IppLineError) as err:
            proto.parse_response(raw)
        assert err.value.reason == reason


def test_line_errors_name_the_rule() -> None:
    assert _reason(b"033A1 # X(1)\r\n") == "tag"
    assert _reason(b"03302# X(3)\r\n") == "space"
    assert _reason(b"03103 $ X(3)\r\n") == "kind"
    assert _reason(b"03102 %oops\r\n") == "syntax"
    assert _reason(b"03104 #X(3)\r\n") == "syntax"


def _reason(line: bytes) -> str:
    with pytest.raises(proto.IppLineError) as err:
        proto.parse_response(line)
    return err.value.reason


def test_bodies_and_errors_round_trip() -> None:
    error = proto.standard_error("1006", "PtMeas")
    line = proto.format_response("00110", proto.ERROR, proto.format_error(error))
    assert line == b'00110 ! Error(2, 1006, "PtMeas", "Surface not found")\r\n'
    assert proto.parse_error(proto.parse_response(line).body) == error
    assert proto.format_response("00030", proto.DATA, "IsHomed(1)") == fixture_lines("simple.res")[5]
    with pytest.raises(ValueError):
        proto.format_response("00030", proto.ACK, "body")
    with pytest.raises(ValueError):
        proto.quote('a "quoted" name')
    with pytest.raises(ValueError):
        proto.number(float("nan"))
    assert proto.number(-0.0) == "0.000000"

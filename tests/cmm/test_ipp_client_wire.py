"""The I++ client on the wire, one rule at a time, against a scripted peer that answers with lines written by
hand from the specification's examples (never our own server)."""

from __future__ import annotations

import re
import socket
from pathlib import Path

import numpy as np
import pytest

from drivers.cmm import BallTarget, IppCMM, IppSession, IppSettings, parse_ipp_url
from drivers.errors import CMMError, CMMProtocolError, CMMServerError, CMMTimeout
from tests.cmm.wire import Responder, ScriptedPeer, session_answers

SESSION = ["StartSession()", "ClearAllErrors()", "IsHomed()", "EnumTools()", 'ChangeTool("Probe1")',
           "SetCoordSystem(MachineCsy)", "OnPtMeasReport(X(), Y(), Z(), IJK(), ER())"]


def plain(tag: str, text: str) -> list[str]:
    return [f"{tag} &", f"{tag} %"]


def commands(peer: ScriptedPeer) -> list[str]:
    return [line[6:] for line in peer.received]


def test_urls() -> None:
    assert parse_ipp_url("ipp://cmm.lab:1294") == ("cmm.lab", 1294, None)
    assert parse_ipp_url("ipp://10.0.0.5") == ("10.0.0.5", 1294, None)
    assert parse_ipp_url("ipp://h:99?log=w.txt") == ("h", 99, "w.txt")
    for bad in ("tcp://h:1", "ipp://", "ipp://h:x", "ipp://h:1?speed=3"):
        with pytest.raises(ValueError, match="Fix:"):
            parse_ipp_url(bad)


def test_an_unreachable_host_names_host_port_and_the_fix() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # bound, not listening: the connection is refused
        with pytest.raises(CMMError, match=rf"127\.0\.0\.1:{port}.*Fix:"):
            IppSession.open_url(f"ipp://127.0.0.1:{port}", connect_timeout_s=2.0)


def test_tags_are_five_digits_unique_and_one_transaction_at_a_time() -> None:
    with ScriptedPeer(lambda tag, text: [f"{tag} &", "<pause>", f"{tag} %"]) as peer:
        session = IppSession.open_url(peer.url)
        for _ in range(4):
            session.call("IsHomed()")
        session.call("GetErrStatusE()")
        session.close()
    tags = [line[:5] for line in peer.received]
    assert all(re.fullmatch(r"\d{5}", t) for t in tags[:4]) and len(set(tags)) == len(tags)
    assert tags[4] == "E0001"  # the fast queue has its own tags
    assert peer.early == []  # nothing went out while a transaction was open
    assert all(line.endswith(b"\r\n") for line in peer.raw.splitlines(keepends=True))


def test_data_lines_come_back_and_an_error_ends_the_transaction() -> None:
    def answer(tag: str, text: str) -> list[str]:
        if text == "EnumTools()":  # EnumTools.res
            return [f"{tag} &", f'{tag} # "RefTool"', f'{tag} # "NoTool"', f'{tag} # "Probe1"', f"{tag} %"]
        if text.startswith("GoTo"):  # Error.res: an error, and then a '%' that some servers send after it
            return [f"{tag} &", f'{tag} ! Error(3,1008, "DoGoTo", "Target position out of machine volume")',
                    f"{tag} %"]
        return plain(tag, text)

    with ScriptedPeer(answer) as peer:
        session = IppSession.open_url(peer.url)
        assert session.call("EnumTools()") == ['"RefTool"', '"NoTool"', '"Probe1"']
        with pytest.raises(CMMServerError) as err:
            session.call("GoTo(X(10000000))")
        assert (err.value.severity, err.value.number, err.value.method) == (3, "1008", "DoGoTo")
        assert "Target position out of machine volume" in str(err.value) and "Fix:" in str(err.value)
        assert session.needs_clear
        session.call("ClearAllErrors()")  # the stray '%' of the GoTo arrives first and is tolerated
        assert session.tolerated["complete after error"] == 1 and not session.needs_clear
        session.close()


def test_server_events_are_kept_and_e0000_carries_no_ack() -> None:
    def answer(tag: str, text: str) -> list[str]:
        if text == "IsHomed()":
            return [f"{tag} &", 'E0000 ! Error(3, 1009, "pressureCheck", "Air pressure out of range")',
                    f"{tag} # IsHomed(1)", f"{tag} %"]
        return [f"{tag} &", "E0000 &", f"{tag} %"]

    with ScriptedPeer(answer) as peer:
        session = IppSession.open_url(peer.url)
        assert session.call("IsHomed()") == ["IsHomed(1)"]
        assert session.events[0].number == "1009" and session.needs_clear
        with pytest.raises(CMMProtocolError, match="E0000 &"):
            session.call("ClearAllErrors()")
        assert session.broken
        with pytest.raises(CMMError, match="cannot go on"):
            session.call("IsHomed()")
        session.close()


@pytest.mark.parametrize(("lines", "quoted"), [
    (["{tag} &", "{tag} #IsHomed(1)", "{tag} %"], "#IsHomed(1)"),  # no space after the kind
    (["{tag} # IsHomed(1)", "{tag} %"], "before the ack"),  # data before its ack
    (["{tag} &", "00777 # IsHomed(1)", "{tag} %"], "00777 # IsHomed(1)"),  # a tag nobody sent
    (["{tag}&"], "no space at position 6"),
    (["{tag} &", "{tag} ! Error(2, 1006, PtMeas, Surface)"], "malformed error"),
])
def test_malformed_or_out_of_order_lines_are_protocol_errors_quoting_the_line(lines: list[str], quoted: str) -> None:
    with ScriptedPeer(lambda tag, text: [x.format(tag=tag) for x in lines] if text == "IsHomed()"
                      else plain(tag, text)) as peer:
        session = IppSession.open_url(peer.url)
        with pytest.raises(CMMProtocolError, match=re.escape(quoted)):
            session.call("IsHomed()")
        session.close()


def test_every_read_has_a_deadline() -> None:
    with ScriptedPeer(lambda tag, text: [f"{tag} &"] if text == "PtMeas()" else plain(tag, text)) as peer:
        session = IppSession.open_url(peer.url, timeout_s=0.3)
        with pytest.raises(CMMTimeout, match="PtMeas"):
            session.call("PtMeas()")
        session.close()  # the open transaction is aborted, errors cleared, the session ended
    assert commands(peer)[1:] == ["AbortE()", "ClearAllErrors()", "EndSession()"]
    assert peer.received[1].startswith("E")


def test_a_dropped_connection_is_an_error_not_a_hang() -> None:
    with ScriptedPeer(lambda tag, text: ["<close>"]) as peer:
        session = IppSession.open_url(peer.url)
        with pytest.raises(CMMError, match="closed the connection"):
            session.call("StartSession()")
        session.close()


def test_the_transcript_is_the_wire(tmp_path: Path) -> None:
    log = tmp_path / "wire.txt"
    with ScriptedPeer(session_answers()) as peer:
        IppCMM(f"{peer.url}?log={log}").close()
    lines = log.read_text().splitlines()
    sent = [x.split(" ", 2)[2] for x in lines if x.split(" ")[1] == ">"]
    assert sent == peer.received
    assert any(x.endswith('< 00004 # "Probe1"') for x in lines)
    with ScriptedPeer(session_answers()) as peer, pytest.raises(CMMError, match=r"already exists.*Fix:"):
        IppCMM(f"{peer.url}?log={log}")


def test_the_session_exchange_and_endsession() -> None:
    with ScriptedPeer(session_answers()) as peer:
        cmm = IppCMM(peer.url)
        assert cmm.tool == "Probe1" and cmm.tools == ["RefTool", "NoTool", "Probe1"]
        cmm.close()
    assert commands(peer) == [*SESSION, "EndSession()"]


def test_homing_only_when_allowed_and_a_named_tool() -> None:
    with ScriptedPeer(session_answers(homed=False)) as peer, pytest.raises(CMMError, match=r"not homed.*--cmm-home"):
        IppCMM(peer.url)
    assert commands(peer)[-1] == "EndSession()"
    with ScriptedPeer(session_answers(homed=False)) as peer:
        IppCMM(peer.url, IppSettings(home=True, tool="RefTool")).close()
    assert commands(peer)[:5] == ["StartSession()", "ClearAllErrors()", "IsHomed()", "Home()", "EnumTools()"]
    assert 'ChangeTool("RefTool")' in commands(peer)
    with ScriptedPeer(session_answers()) as peer, pytest.raises(CMMError, match=r"Probe9.*RefTool, NoTool, Probe1"):
        IppCMM(peer.url, IppSettings(tool="Probe9"))


def sphere_answers(centre: np.ndarray, reach: float, failures: dict[int, str]) -> Responder:
    """PtMeas answered with the tip centre on a sphere of radius `reach` (ball + tip), ER(1.5);
    `failures`: PtMeas number -> the literal error line that it gets instead."""
    count = [0]

    def answer(tag: str, text: str) -> list[str]:
        if not text.startswith("PtMeas"):
            return plain(tag, text)
        count[0] += 1
        if count[0] in failures:
            return [f"{tag} &", f"{tag} ! {failures[count[0]]}"]
        values = [float(v) for v in re.findall(r"[-+]?\d+\.\d+", text)]
        normal = np.array(values[3:6])
        point = centre + reach * normal
        return [f"{tag} &", f"{tag} # X({point[0]:.6f}), Y({point[1]:.6f}), Z({point[2]:.6f}), "
                f"IJK({normal[0]:.6f}, {normal[1]:.6f}, {normal[2]:.6f}), ER(1.5)", f"{tag} %"]
    return session_answers(answer)


def test_a_repairable_error_is_cleared_and_the_point_retried() -> None:
    centre = np.array([100.0, 200.0, 300.0])
    with ScriptedPeer(sphere_answers(centre, 11.5, {2: 'Error(2, 1006, "PtMeas", "Surface not found")'})) as peer, IppCMM(peer.url) as cmm:
        m = cmm.measure_balls({"B1": BallTarget((101.0, 199.0, 300.5), 10.0)})
    np.testing.assert_allclose(m.balls["B1"], centre, atol=1e-5)
    assert m.fits["B1"].points == 5 and abs(m.fits["B1"].radius - 11.5) < 1e-5
    sent = commands(peer)
    failed = [k for k, c in enumerate(sent) if c.startswith("PtMeas")][1]
    assert sent[failed + 1] == "ClearAllErrors()"
    assert sent[failed + 2].startswith("GoTo") and sent[failed + 3].startswith("GoTo")  # out along its line, up
    assert sent[failed + 4] == sent[failed]  # the same point again
    assert [o.outcome for o in m.probes] == ["ok", "1006", "ok", "ok", "ok", "ok"]


def test_a_point_that_fails_twice_makes_the_ball_missing() -> None:
    error = 'Error(2, 1006, "PtMeas", "Surface not found")'
    with ScriptedPeer(sphere_answers(np.zeros(3), 11.5, {1: error, 2: error})) as peer, IppCMM(peer.url) as cmm:
        m = cmm.measure_balls({"P1": BallTarget((0.0, 0.0, 0.0), 10.0)})
    assert m.missing == ("P1",) and "failed twice" in m.extra["missing.P1"]
    assert commands(peer)[-1] == "EndSession()"


def test_severity_3_stops_the_measurement_and_names_number_method_text() -> None:
    failures = {3: 'Error(3, 2504, "PtMeas", "Collision")'}
    with ScriptedPeer(sphere_answers(np.zeros(3), 11.5, failures)) as peer, IppCMM(peer.url) as cmm:
        with pytest.raises(CMMServerError, match=r"2504.*PtMeas: Collision"):
            cmm.measure_balls({"P1": BallTarget((0.0, 0.0, 0.0), 10.0)})
        assert not cmm.available and "2504" in cmm.unavailable_reason
        with pytest.raises(CMMError, match="2504"):  # the machine needs its user: no retry, no reconnect
            cmm.measure_balls({"P1": BallTarget((0.0, 0.0, 0.0), 10.0)})
    sent = commands(peer)
    assert sum(c.startswith("PtMeas") for c in sent) == 3
    assert sent[-2:] == ["ClearAllErrors()", "EndSession()"]


def test_a_poor_fit_is_probed_once_more_then_missing() -> None:
    poor = sphere_answers(np.zeros(3), 12.5, {})  # the radius does not fit ball + tip
    with ScriptedPeer(poor) as peer, IppCMM(peer.url) as cmm:
        m = cmm.measure_balls({"P1": BallTarget((0.0, 0.0, 0.0), 10.0)})
    assert m.missing == ("P1",) and "poor fit" in m.extra["missing.P1"]
    assert sum(c.startswith("PtMeas") for c in commands(peer)) == 10

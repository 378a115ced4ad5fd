"""The rig file's buses: `[[rig.bus]]` tables and `bus = ...` on a leg or a node, and the errors that say what
to fix."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.canopen.rig import RigBus, RigFileError, load_rig
from tests.drivers.rig_files import TWO_BUSES, rig_text, write_rig
from tests.helpers import REPO_ROOT

ONE_BUS_RIGS = sorted(p.name for p in (REPO_ROOT / "configs").glob("rig-*.toml") if "[[rig.bus]]" not in p.read_text())


def test_the_shipped_rigs_are_the_one_bus_ones_and_the_two_bus_example() -> None:
    assert ONE_BUS_RIGS == ["rig-cia406-cia408.toml", "rig-cia406-linear.toml", "rig-cia406-rotary.toml", "rig-cia408.toml",
                            "rig-ours.toml"]
    two = load_rig(REPO_ROOT / "configs" / "rig-two-buses.toml")
    assert two.buses == (RigBus("a"), RigBus("b"))
    assert [n.bus for n in two.encoders] == [n.bus for n in two.drives] == ["a", "a", "a", "b", "b", "b"]
    ours = load_rig(REPO_ROOT / "configs" / "rig-ours.toml")
    assert [(n.node_id, n.device.path) for n in two.nodes] == [(n.node_id, n.device.path) for n in ours.nodes]


@pytest.mark.parametrize("name", ONE_BUS_RIGS)
def test_a_shipped_rig_without_bus_tables_is_one_bus_a_at_1_mbit(name: str) -> None:
    rig = load_rig(REPO_ROOT / "configs" / name)
    assert rig.buses == (RigBus("a", None),) and rig.buses[0].bitrate_bps == 1_000_000
    assert {n.bus for n in rig.nodes} == {"a"} and len(rig.bus_nodes("a")) == 12


def test_legs_and_nodes_name_their_bus(tmp_path: Path) -> None:
    rig = load_rig(write_rig(tmp_path, "two.toml", TWO_BUSES))
    assert [b.name for b in rig.buses] == ["a", "b"]
    assert [n.bus for n in rig.encoders] == ["a", "a", "a", "b", "b", "b"]
    assert [n.bus for n in rig.drives] == ["a", "a", "a", "b", "b", "b"]
    # a node's own key beats its leg's, which beats the role's default table; none of them: the first bus
    text = rig_text([None, "b", "b", None, None, None], ["a", "b"], {"b": 500_000}, extra_drive='bus = "b"')
    text = text.replace("encoder_node = 3\n", 'encoder_node = 3\nencoder_bus = "a"\n')
    rig = load_rig(write_rig(tmp_path, "mixed.toml", text))
    assert [n.bus for n in rig.encoders] == ["a", "b", "a", "a", "a", "a"]
    assert [n.bus for n in rig.drives] == ["b"] * 6
    assert rig.buses[1] == RigBus("b", 500_000)


@pytest.mark.parametrize(("text", "expected"), [
    (rig_text(["a", "a", "a", "c", "c", "c"], ["a", "b"]),
     r'bad\.toml, line 26: \[\[rig\.leg\]\] 4 bus = \'c\' is not a bus of the file \(buses: a, b\)\. Fix: add '
     r'\[\[rig\.bus\]\] name = "c", or give one of a, b'),
    (rig_text(["a"] * 6, ["a", "b"]),
     r'bad\.toml, line 9: \[\[rig\.bus\]\] 2 \(name = "b"\) has no nodes\. Fix: put legs on it with bus = "b"'),
    (rig_text(["a"] * 6, ["a", "a"]), r'\[\[rig\.bus\]\] 2: name = "a" is taken by an earlier bus'),
    (rig_text(["a"] * 6, ["a"], {"a": 5_000_000}), r"\[\[rig\.bus\]\] 1: bitrate = 5000000 is not a classic CAN"),
    (rig_text() + "[[rig.bus]]\nbitrate = 1000000\n", r"\[\[rig\.bus\]\] 1: no name\. Fix: give it one"),
    (rig_text() + '[[rig.bus]]\nname = "a"\nport = "can0"\n', r"\[\[rig\.bus\]\] 1: unknown keys port"),
    (rig_text() + '[[rig.bus]]\nname = "a"\nchannel = "can0,can1"\n',
     r"\[\[rig\.bus\]\] 1: channel = 'can0,can1'\. Fix: give the python-can channel as a string without commas"),
    (rig_text() + '[[rig.bus]]\nname = "a"\ninterface = 3\n', r"\[\[rig\.bus\]\] 1: interface = 3\. Fix:"),
    (rig_text() + '[rig.bus]\nname = "a"\n', r"rig\.bus must be an array of tables\. Fix: write each bus as"),
    (rig_text(extra_drive='bus = "z"'),
     r"bad\.toml, line 7: \[rig\.drive\] bus = 'z' is not a bus of the file \(buses: a\)"),
], ids=["unknown bus", "bus without nodes", "two of one name", "bit rate", "no name", "unknown key",
        "two channels for one bus", "interface not a string", "not an array", "unknown bus in a default table"])
def test_a_bad_bus_is_one_line_naming_the_file_the_key_and_the_fix(tmp_path: Path, text: str, expected: str) -> None:
    with pytest.raises(RigFileError, match=expected) as error:
        load_rig(write_rig(tmp_path, "bad.toml", text))
    assert "\n" not in str(error.value) and "Fix:" in str(error.value)


def test_a_bus_may_name_its_interface_and_channel(tmp_path: Path) -> None:
    text = rig_text(["a", "a", "a", "b", "b", "b"], ["a", "b"])
    text = text.replace('name = "a"\n', 'name = "a"\ninterface = "socketcan"\nchannel = "can0"\n', 1)
    text = text.replace('name = "b"\n', 'name = "b"\nchannel = "can1"\n', 1)
    rig = load_rig(write_rig(tmp_path, "reach.toml", text))
    assert rig.buses == (RigBus("a", None, "socketcan", "can0"), RigBus("b", None, None, "can1"))

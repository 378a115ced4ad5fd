"""`stewart sim`: the simulated hexapod (sim_backend) as its own process until SIGINT/SIGTERM.

Writes the endpoints JSON (can_interface, can_channel, can_bitrate, cmm_port, ..., and `buses`: the same per
bus of the rig) once everything listens, prints it on stdout, and the truth file if asked. A rig of several
buses is served on a transport per bus; can_channel then holds one channel per bus, comma-separated.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import signal
import sys
import threading
import time
from types import FrameType
from typing import Any

from drivers.canopen import protocol as cp
from hil.cli.options import add_force, add_geometry
from hil.cli.outputs import OutputPlan
from hil.session import WIRE_LINE
from sim_backend import (
    CMM_KINDS,
    TRANSPORTS,
    PlantConfig,
    ProbeConfig,
    SimConfig,
    SimError,
    Simulator,
    control_call,
    describe_wire,
)


def _serve_control(sim: Simulator, done: threading.Event) -> None:
    """Answer one JSON request per stdin line; stdin closing stops the sim."""
    for line in sys.stdin:
        try:
            request = json.loads(line)
            reply = control_call(sim, request) if isinstance(request, dict) else {"ok": False, "error": "not an object"}
        except json.JSONDecodeError as exc:
            reply = {"ok": False, "error": f"bad JSON: {exc}"}
        print(json.dumps(reply), flush=True)
    done.set()


def add_subparser(subparsers: Any) -> None:
    """Register `sim`."""
    parser = subparsers.add_parser(
        "sim", help="simulated hexapod (CAN legs, CMM on a pty or as an I++ server) as its own process",
        description="Simulated hexapod (legs, encoders, drives on CAN; CMM on a pty) for the controller to drive.",
        epilog="The controller connects with the endpoints file: e.g. "
               "can.Bus(interface=ep['can_interface'], channel=ep['can_channel'], bitrate=ep['can_bitrate']).")
    parser.add_argument("--transport", choices=TRANSPORTS, default="slcan",
                        help="slcan: serial CAN adapter on a pty (default); virtual: python-can virtual bus "
                             "(same process only); socketcan: a vcan interface")
    parser.add_argument("--channel", default=None,
                        help="virtual channel name or socketcan interface (default stewart-sim / vcan0); a rig of "
                             "several buses: one per bus, comma-separated (default NAME-a, NAME-b / vcan0, vcan1)")
    parser.add_argument("--bitrate", type=int, default=cp.BITRATE, help="CAN bit rate in bit/s (default 1000000)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the true geometry, CMM frame and noises")
    add_geometry(parser, "nominal geometry TOML")
    parser.add_argument("--truth", default=None, help="write the TRUE geometry here (evaluation only)")
    add_force(parser)
    parser.add_argument("--endpoints", default=None, help="write the endpoints JSON here")
    devices = parser.add_mutually_exclusive_group()
    devices.add_argument("--rig", default=None, metavar="RIG.toml",
                         help="impersonate the devices of this rig file (node ids, device files; "
                              "docs/can-protocol.md 'Bringing your own devices'); default: our own legs")
    devices.add_argument("--devices", default=None, metavar="ENCODER.eds",
                         help="impersonate six encoders of this device file (node ids 1..6), with our drives")
    parser.add_argument("--slcan-ports", type=int, default=1,
                        help="number of slcan adapters on the bus (a rig of several buses: on each, a pty each)")
    parser.add_argument("--bus-timing", action="store_true",
                        help="keep the wire's time: a frame holds its bus for its bits at the bus's bit rate (real stuff "
                             "bits), the lowest CAN id wins when several wait; an overloaded bus shows as late and "
                             "queued frames (default: frames take no time; docs/can-protocol.md)")
    parser.add_argument("--cmm", choices=CMM_KINDS, default="serial",
                        help="serial: the line-protocol CMM on a pty (default); ipp: an I++ DME server on a loopback "
                             "TCP port that probes points (its ipp:// URL is the endpoints' cmm_port)")
    parser.add_argument("--cmm-time", type=float, default=0.3, help="CMM measuring time in s (default 0.3)")
    parser.add_argument("--cmm-noise", type=float, default=0.005, help="CMM noise per coordinate, mm (1 sigma)")
    probe = ProbeConfig()
    parser.add_argument("--cmm-probe-noise", type=float, default=probe.noise_mm, metavar="MM",
                        help=f"I++ CMM: probing noise per axis, mm 1 sigma (default {probe.noise_mm:g})")
    parser.add_argument("--cmm-probe-time", type=float, default=probe.probe_time_s, metavar="S",
                        help=f"I++ CMM: time per PtMeas in s (default {probe.probe_time_s:g})")
    parser.add_argument("--cmm-tip-radius", type=float, default=probe.tip_radius_mm, metavar="MM",
                        help=f"I++ CMM: probe tip radius, mm (default {probe.tip_radius_mm:g})")
    parser.add_argument("--cmm-ball-radius", type=float, default=probe.ball_radius_mm, metavar="MM",
                        help=f"I++ CMM: tooling ball radius, mm (default {probe.ball_radius_mm:g})")
    parser.add_argument("--encoder-noise", type=float, default=0.0005, help="encoder noise, mm (1 sigma)")
    parser.add_argument("--bandwidth", type=float, default=15.0, help="leg servo bandwidth in Hz")
    parser.add_argument("--control-stdin", action="store_true",
                        help="test hook: read JSON fault-injection requests on stdin, answer on stdout; exit at EOF")
    parser.add_argument("--realtime", type=int, default=0, metavar="PRIO",
                        help="run with SCHED_FIFO priority PRIO (1-99; needs the right to), like a HIL rig")
    parser.add_argument("--duration", type=float, default=None, help="stop after this many s (default: run until signalled)")
    parser.set_defaults(run=run_sim)


def run_sim(args: argparse.Namespace) -> int:
    """Run the simulator until SIGINT/SIGTERM, stdin EOF (with --control-stdin) or --duration."""
    OutputPlan().read(args.geometry, args.rig, args.devices).write(args.truth, "true geometry").check(args.force)
    channel = args.channel or ("vcan0" if args.transport == "socketcan" else "stewart-sim")
    channels = tuple(c.strip() for c in channel.split(",")) if "," in channel else ()
    plant = PlantConfig(bandwidth_hz=args.bandwidth, encoder_noise_mm=args.encoder_noise,
                        cmm_noise_mm=args.cmm_noise, cmm_time_s=args.cmm_time)
    probe = ProbeConfig(ball_radius_mm=args.cmm_ball_radius, tip_radius_mm=args.cmm_tip_radius,
                        noise_mm=args.cmm_probe_noise, probe_time_s=args.cmm_probe_time)
    config = SimConfig(transport=args.transport, channel=channels[0] if channels else channel, channels=channels,
                       bitrate=args.bitrate, seed=args.seed,
                       geometry_path=args.geometry, truth_path=args.truth, plant=plant,
                       slcan_ports=args.slcan_ports, rig_path=args.rig, encoder_device=args.devices,
                       cmm=args.cmm, probe=probe, bus_timing=args.bus_timing)
    done = threading.Event()  # set by the control channel's thread
    signalled: list[int] = []  # by the handler: no lock there, as a signal may come while one is handled

    def on_signal(signum: int, frame: FrameType | None) -> None:
        signalled.append(signum)

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    if args.realtime:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.realtime))  # threads inherit it
        except (OSError, AttributeError) as exc:
            print(f"stewart sim: cannot get SCHED_FIFO {args.realtime}: {exc}; running at normal priority",
                  file=sys.stderr)
    try:
        sim = Simulator(config)
        sim.start()
        if args.realtime:  # a full collection of the heap would stall the nodes for 10-20 ms
            gc.collect()
            gc.freeze()
            gc.set_threshold(700, 10, 100)
    except (SimError, OSError, ValueError) as exc:
        print(f"stewart sim: {exc}", file=sys.stderr)
        return 2
    try:
        if args.transport == "virtual":
            print("stewart sim: note: a virtual bus is only reachable from this process", file=sys.stderr)
        if args.endpoints:
            sim.write_endpoints(args.endpoints)
        print(json.dumps(sim.endpoints()), flush=True)
        if args.control_stdin:
            threading.Thread(target=_serve_control, args=(sim, done), name="sim-control", daemon=True).start()
        deadline = None if args.duration is None else time.monotonic() + args.duration
        while not signalled and not done.wait(0.1) and (deadline is None or time.monotonic() < deadline):
            pass
    finally:
        if sim.wires:
            for stats in sim.bus_timing()["buses"]:
                print(WIRE_LINE + describe_wire(stats), file=sys.stderr, flush=True)
        sim.stop()
    return 0

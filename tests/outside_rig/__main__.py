"""`python3 -m tests.outside_rig --rig R.toml --can-channel GROUP --can-port PORT [--seed N]`: serve the outside
rig on python-can's udp_multicast bus and an I++ server on loopback; one JSON line of endpoints on stdout, then
until SIGTERM or SIGINT."""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import sys
import time
from pathlib import Path

import can

from kinematics import default_geometry_path, load_geometry
from tests.outside_rig.rig import OutsideRig, read_rig_file
from tests.outside_rig.truth import cmm_frame_guess, hidden_truth


def _enlarge_receive_buffer(bus: can.BusABC, size: int = 8 << 20) -> None:
    """Frames wait in the kernel through a pause of this process instead of being dropped (a socket bus only)."""
    try:
        fd = bus.fileno()
    except NotImplementedError:
        return
    if fd < 0:
        return
    with socket.fromfd(fd, socket.AF_INET, socket.SOCK_DGRAM) as sock:  # a duplicate of the bus's descriptor
        for option in (getattr(socket, "SO_RCVBUFFORCE", 33), socket.SO_RCVBUF):
            try:
                sock.setsockopt(socket.SOL_SOCKET, option, size)
                return
            except OSError:
                continue


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python3 -m tests.outside_rig", description=__doc__)
    parser.add_argument("--rig", required=True, help="rig file: device files and node ids")
    parser.add_argument("--can-interface", default="udp_multicast", help="python-can interface")
    parser.add_argument("--can-channel", required=True, help="python-can channel (udp_multicast: the group)")
    parser.add_argument("--can-port", type=int, default=43113, help="udp_multicast: the UDP port")
    parser.add_argument("--geometry", default=str(default_geometry_path()), help="the nominal geometry")
    parser.add_argument("--seed", type=int, default=0, help="seed of the hidden truth and of the CMM's noise")
    parser.add_argument("--cmm-port", type=int, default=0, help="I++ server port on 127.0.0.1 (0: any free)")
    parser.add_argument("--cmm-noise-um", type=float, default=3.0, help="CMM noise per coordinate, µm")
    parser.add_argument("--realtime", type=int, default=0, metavar="PRIO",
                        help="SCHED_FIFO priority of every thread of the rig, as devices answer in their own time "
                             "whatever the host's load (default 0: normal scheduling)")
    args = parser.parse_args(argv)
    if args.realtime:  # before any thread starts: they inherit it
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.realtime))
        except (OSError, AttributeError) as error:
            print(f"warning: no real-time scheduling for the outside rig: {error}", file=sys.stderr)
    truth = hidden_truth(load_geometry(args.geometry), args.seed)
    options = {"port": args.can_port} if args.can_interface == "udp_multicast" else {}
    signalled: list[int] = []  # no lock in the handler: a second signal may come while one is handled
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda signum, _frame: signalled.append(signum))
    with can.Bus(interface=args.can_interface, channel=args.can_channel, **options) as bus:
        _enlarge_receive_buffer(bus)
        rig = OutsideRig(bus, read_rig_file(Path(args.rig)), truth, args.seed,
                         cmm_noise_mm=args.cmm_noise_um / 1000.0).start()
        try:
            print(json.dumps({"can_interface": args.can_interface, "can_channel": args.can_channel,
                              "can_port": args.can_port, "cmm": f"ipp://127.0.0.1:{rig.cmm.port}",
                              "cmm_frame_guess": cmm_frame_guess(), "seed": args.seed}), flush=True)
            while not signalled:
                time.sleep(0.1)
        finally:
            rig.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())

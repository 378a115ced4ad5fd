"""Stream a sine sweep to `stewart follow` and print what the feedback says (Python standard library only).

    python3 sine_sender.py --to 127.0.0.1:25000 --listen 127.0.0.1:25001 --duration 20

Each datagram (docs/follow.md): little-endian u32 magic "STWP", u32 sequence, f64 sender time s, then
x, y, z mm and roll, pitch, yaw degrees as f64. The sweep: `--amplitude` mm in x and z and `--roll` degrees
about `--centre`, at `--frequency` Hz, sent `--rate` times a second. Copy it into your model's language.
"""

import argparse
import math
import socket
import struct
import time

SAMPLE = struct.Struct("<4sId6d")  # magic, sequence, sender time, x y z mm, roll pitch yaw deg: 64 bytes
FEEDBACK = struct.Struct("<4sId6dII")  # magic, cycle, time, measured pose, state code, sequence followed: 72 bytes


def address(text):
    host, _, port = text.rpartition(":")
    return host, int(port)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--to", type=address, default=("127.0.0.1", 25000), help="stewart follow's --udp")
    parser.add_argument("--listen", type=address, help="stewart follow's --feedback: print what comes back")
    parser.add_argument("--rate", type=float, default=500.0, help="samples per second (default 500)")
    parser.add_argument("--duration", type=float, default=20.0, help="seconds (default 20)")
    parser.add_argument("--frequency", type=float, default=0.5, help="Hz (default 0.5)")
    parser.add_argument("--amplitude", type=float, default=20.0, help="mm in x and z (default 20)")
    parser.add_argument("--roll", type=float, default=1.0, help="degrees of roll (default 1)")
    parser.add_argument("--centre", default="0,0,1800,0,0,0", help="x,y,z,roll,pitch,yaw mm, deg (default "
                                                                    "0,0,1800,0,0,0: the shipped geometry's home)")
    args = parser.parse_args()
    centre = [float(v) for v in args.centre.split(",")]
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    back = None
    if args.listen:
        back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        back.bind(args.listen)
        back.setblocking(False)
    feedbacks, last, first_cycle = 0, None, None
    start = time.monotonic()
    count = int(args.duration * args.rate)
    for sequence in range(count):
        t = sequence / args.rate
        while time.monotonic() - start < t:  # pace the samples on the sender's clock
            time.sleep(min(0.0005, max(0.0, t - (time.monotonic() - start))))
        s = math.sin(2 * math.pi * args.frequency * t)
        pose = list(centre)
        pose[0] += args.amplitude * s
        pose[2] += args.amplitude * s
        pose[3] += args.roll * s
        out.sendto(SAMPLE.pack(b"STWP", sequence, t, *pose), args.to)
        while back is not None:
            try:
                data = back.recv(128)
            except BlockingIOError:
                break
            if len(data) == FEEDBACK.size and data[:4] == b"STWM":
                feedbacks, last = feedbacks + 1, FEEDBACK.unpack(data)
                first_cycle = last[1] if first_cycle is None else first_cycle
        if back is not None and last is not None and sequence % int(args.rate) == 0:
            _, cycle, _, x, _, z, roll, _, _, state, followed = last
            print(f"t {t:5.1f} s  cycle {cycle}  state {state}  followed {followed}  measured x {x:8.3f} "
                  f"z {z:8.3f} mm  roll {roll:7.4f} deg")
    text = f"sent {count} samples"
    if back is not None and last is not None:
        cycles = last[1] - first_cycle + 1
        text += f"; {feedbacks} feedbacks received for {cycles} cycles ({100.0 * feedbacks / cycles:.1f} %)"
    print(text)


if __name__ == "__main__":
    main()

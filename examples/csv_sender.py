"""Replay a trajectory CSV to `stewart follow` over UDP, in real time (Python standard library only).

    python3 csv_sender.py TRAJ.csv --to 127.0.0.1:25000 [--rate 500] [--loop]

The file has the columns t_s,x_mm,y_mm,z_mm,roll_deg,pitch_deg,yaw_deg (the same as `stewart follow --file`).
The pose is interpolated between rows and sent `--rate` times a second, each in one datagram (docs/follow.md):
little-endian u32 magic "STWP", u32 sequence, f64 sender time s, six f64 x, y, z mm, roll, pitch, yaw deg.
"""

import argparse
import bisect
import csv
import socket
import struct
import time

SAMPLE = struct.Struct("<4sId6d")


def address(text):
    host, _, port = text.rpartition(":")
    return host, int(port)


def read(path):
    with open(path, newline="") as stream:
        rows = [row for row in csv.reader(stream) if row and not row[0].startswith("#")]
    if rows[0] != ["t_s", "x_mm", "y_mm", "z_mm", "roll_deg", "pitch_deg", "yaw_deg"]:
        raise SystemExit(f"error: {path}: the first line must be t_s,x_mm,y_mm,z_mm,roll_deg,pitch_deg,yaw_deg")
    table = [[float(v) for v in row] for row in rows[1:]]
    t0 = table[0][0]
    return [row[0] - t0 for row in table], [row[1:] for row in table]


def pose_at(times, poses, t):
    k = max(0, min(bisect.bisect_right(times, t) - 1, len(times) - 2))
    if len(times) == 1:
        return poses[0]
    f = max(0.0, min(1.0, (t - times[k]) / (times[k + 1] - times[k])))
    return [a + f * (b - a) for a, b in zip(poses[k], poses[k + 1], strict=True)]


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("file")
    parser.add_argument("--to", type=address, default=("127.0.0.1", 25000), help="stewart follow's --udp")
    parser.add_argument("--rate", type=float, default=500.0, help="samples per second (default 500)")
    parser.add_argument("--loop", action="store_true", help="play the file again and again (Ctrl-C ends)")
    args = parser.parse_args()
    times, poses = read(args.file)
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    start, sequence = time.monotonic(), 0
    while True:
        t = sequence / args.rate
        if t > times[-1] and not args.loop:
            break
        while time.monotonic() - start < t:
            time.sleep(min(0.0005, max(0.0, t - (time.monotonic() - start))))
        pose = pose_at(times, poses, t % times[-1] if args.loop and times[-1] > 0 else t)
        out.sendto(SAMPLE.pack(b"STWP", sequence % 2**32, t, *pose), args.to)
        sequence += 1
    print(f"sent {sequence} samples")


if __name__ == "__main__":
    main()

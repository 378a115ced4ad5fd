"""Following a pose stream: the datagrams (docs/follow.md), the UDP receiver and feedback, trajectory files,
and the session behind `stewart follow`. The per-cycle set-point itself is hil.loop.streaming."""

from hil.follow.datagrams import (
    FEEDBACK,
    FEEDBACK_MAGIC,
    SAMPLE,
    SAMPLE_MAGIC,
    DatagramError,
    FeedbackDatagram,
    PoseDatagram,
    decode_feedback,
    decode_sample,
    encode_feedback,
    encode_sample,
    is_newer,
)
from hil.follow.session import FollowReport, FollowSettings, run_follow
from hil.follow.trajectory_file import COLUMNS, FileSource, load_trajectory
from hil.follow.udp import FeedbackSender, FollowError, StreamCounts, UdpStream, bind_udp, parse_address

__all__ = [
    "COLUMNS", "FEEDBACK", "FEEDBACK_MAGIC", "SAMPLE", "SAMPLE_MAGIC", "DatagramError", "FeedbackDatagram",
    "FeedbackSender", "FileSource", "FollowError", "FollowReport", "FollowSettings", "PoseDatagram",
    "StreamCounts", "UdpStream", "bind_udp", "decode_feedback", "decode_sample", "encode_feedback",
    "encode_sample", "is_newer", "load_trajectory", "parse_address", "run_follow",
]

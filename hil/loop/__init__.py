"""The hot path only: the real-time loop (thread, timer), the cycle, the controller and its commands, the
supervisor, the states, the trajectory, the streamed set-point (streaming) and the recorder. Imports nothing
of hil.view or hil.cli.
"""

from hil.loop.controller import Controller
from hil.loop.states import ControllerConfig, ControllerError, Logger, State
from hil.loop.streaming import STATE_CODES, FollowStats, SampleSource, StreamFollower, StreamSample, refusal
from hil.loop.trajectory import MotionLimits, check_target

__all__ = [
    "STATE_CODES", "Controller", "ControllerConfig", "ControllerError", "FollowStats", "Logger", "MotionLimits",
    "SampleSource", "State", "StreamFollower", "StreamSample", "check_target", "refusal",
]

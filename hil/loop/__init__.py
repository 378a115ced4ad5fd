"""The hot path only: the real-time loop (thread, timer), the cycle, the controller and its commands, the
supervisor, the states, the trajectory and the recorder. Imports nothing of hil.view or hil.cli.
"""

from hil.loop.controller import Controller
from hil.loop.states import ControllerConfig, ControllerError, Logger, State
from hil.loop.trajectory import MotionLimits, check_target

__all__ = [
    "Controller", "ControllerConfig", "ControllerError", "Logger", "MotionLimits", "State", "check_target",
]

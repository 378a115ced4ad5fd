"""Coordinate measuring machines: the serial CMM (a line protocol with CRC) and the I++ DME client that probes
the tooling balls and fits their spheres. Knows nothing of CANopen.

`drivers.cmm.serial_protocol` and `drivers.cmm.ipp_protocol` (the line codecs) are public as modules: the
simulated CMMs speak them too. `open_cmm(port)` picks the driver by the port's scheme (`ipp://` or serial).
"""

from drivers.cmm.balls_file import read_balls_file
from drivers.cmm.ipp_client import IppSession, parse_ipp_url
from drivers.cmm.ipp_cmm import BallTarget, IppCMM, IppSettings
from drivers.cmm.measurement import CMMMeasurement, ProbeRecord
from drivers.cmm.serial_cmm import CMM
from drivers.cmm.sphere_fit import SphereFit, SphereFitError, fit_sphere, probe_plan

AnyCMM = CMM | IppCMM  # what the campaign drives: both report ball centres by id from measure()


def is_ipp(port: str) -> bool:
    """True when `port` is an I++ DME URL (ipp://HOST:PORT)."""
    return port.startswith("ipp://")


def open_cmm(port: str, timeout_s: float = 5.0, retries: int = 1,
             ipp: IppSettings | None = None) -> AnyCMM:
    """The CMM driver for `port`: IppCMM for ipp://HOST:PORT (with `ipp` settings), else the serial CMM."""
    if is_ipp(port):
        return IppCMM(port, ipp or IppSettings())
    return CMM(port, timeout_s=timeout_s, retries=retries)


__all__ = [
    "CMM", "AnyCMM", "BallTarget", "CMMMeasurement", "IppCMM", "IppSession", "IppSettings", "ProbeRecord", "SphereFit",
    "SphereFitError", "fit_sphere", "is_ipp", "open_cmm", "parse_ipp_url", "probe_plan", "read_balls_file",
]

"""The MCAP log: its format (topics, schemas, codecs), the writer, the writer process and the CAN export.

`hil.log.format` is public as a module (its topic names and codecs are the log's format).
"""

from hil.log.can_export import CAN_SUFFIXES, CanExportError, frames_from_log, write_can_log
from hil.log.process import ProcessLogWriter
from hil.log.writer import QueuedLog, software_version

__all__ = [
    "CAN_SUFFIXES", "CanExportError", "ProcessLogWriter", "QueuedLog", "frames_from_log",
    "software_version", "write_can_log",
]

"""The log writer's own process (`python -m hil.log`), started by `hil.log.ProcessLogWriter`.

Its own entry point: a module that the package imports must not also be run as __main__, or it would exist
twice in the process.
"""

import sys

from hil.log.process import main

sys.exit(main())

"""`python -m hil.cli ...` is the `stewart` command."""

import sys

from hil.cli import main

sys.exit(main())

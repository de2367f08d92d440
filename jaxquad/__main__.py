"""`python -m jaxquad ...`: the `jaxquad` command line, for an environment without its script."""

import sys

from .cli import main

sys.exit(main())

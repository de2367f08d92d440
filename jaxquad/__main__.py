"""`python -m jaxquad ARGS`: the `jaxquad` command line."""

import sys

from jaxquad.cli.commands import main

sys.exit(main())

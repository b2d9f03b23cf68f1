"""`python -m geomdet.cli ...`: the same as the `geomdet` command."""
import sys

from . import main

sys.exit(main())

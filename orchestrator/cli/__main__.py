"""`python -m clutterscope.orchestrator.cli`: the `clutterscope` command."""

import sys

from ._main import main

sys.exit(main())

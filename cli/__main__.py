"""``python -m sinusim.cli``: the same as the ``sinusim`` command."""

import sys

from sinusim.cli.main import main

sys.exit(main())

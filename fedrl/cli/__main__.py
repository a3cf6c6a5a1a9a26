"""``python -m fedrl.cli``: the same as the ``brfed`` command."""

import sys

from fedrl.cli import main

sys.exit(main())

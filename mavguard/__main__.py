"""``python -m mavguard``: the same as the ``mavguard`` command."""

import sys

from mavguard.cli import main

sys.exit(main())

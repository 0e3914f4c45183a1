"""``python -m visplan``: the same as the ``visplan`` command."""

import sys

from visplan.cli import main

if __name__ == "__main__":
    sys.exit(main())

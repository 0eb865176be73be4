"""``python -m ismpc_gen.cli``: the command line (:func:`ismpc_gen.cli.main`)."""

import sys

from . import main

if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

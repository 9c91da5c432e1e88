"""``python -m lift3dvla.cli``: the same as the ``lift3dvla`` console script."""

import sys

from lift3dvla.cli import main

sys.exit(main())

"""``python -m cape_lite.study ACTION …`` (see :mod:`cape_lite.study.cli`)."""
import sys

from .cli import main

sys.exit(main())

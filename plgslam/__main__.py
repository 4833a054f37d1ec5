"""``python -m plgslam``: the ``plgslam`` command."""
import sys

from .cli import main

sys.exit(main())

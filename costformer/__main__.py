"""``python -m costformer`` is the ``costformer`` command."""
import sys

from .cli import main

sys.exit(main())

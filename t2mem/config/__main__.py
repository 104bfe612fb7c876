"""``python -m t2mem.config NAME [--stage S] [--recipe R]``: see ``t2mem.plan``."""

import sys

from t2mem.plan import main

sys.exit(main())

"""``python -m kornia_lk``: the ``kornia-lk`` command line."""

from __future__ import annotations

import sys

from kornia_lk.cli import main

__all__: list[str] = []

if __name__ == "__main__":
    sys.exit(main())

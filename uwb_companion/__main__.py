"""``python -m uwb_companion``: the same CLI as the ``uwb-companion`` console script."""

from __future__ import annotations

from uwb_companion.cli import main

if __name__ == "__main__":
    main()

"""``python -m hpgm_ros <command> ...``: see :mod:`hpgm_ros.cli`."""
import sys

from hpgm_ros.cli import main

if __name__ == "__main__":
    sys.exit(main())

"""Sub-commands of ``python -m hpgm_ros``; each module defines ``add_arguments(parser)`` and ``run(args) -> int``."""

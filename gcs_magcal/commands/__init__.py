"""One module per ``gcs-magcal`` command: ``add_arguments(parser)`` and ``run(args) -> int``."""

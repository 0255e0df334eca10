"""Recorded files: the tlog record walker and frame decoder (``records``), the first pass and
its events (``recording``), the tlog and DataFlash readers (``tlog``, ``dataflash``) and
parameter files (``param_file``). Nothing here opens a socket or knows the session."""

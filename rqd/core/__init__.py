"""The pure core: the mode machine, failsafes and validated requests (no I/O)."""

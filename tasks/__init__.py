"""Thin Prefect tasks: load, call the numeric core in ``calibration/``, persist.

Every cached task uses :data:`tasks.caching.CONTENT_INPUTS`, so its key is built from
the contents of its input files, its configuration and the code version.
"""

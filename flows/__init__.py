"""Prefect flows that compose the tasks, and the ``trajcal`` command line that runs them."""

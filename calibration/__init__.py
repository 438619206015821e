"""trajcal's numeric core: one module per stage of the method, no Prefect imports.

Arrays, DataFrames and paths go in, result objects come out, so every stage can
be used from a notebook as well as from the Prefect tasks in ``tasks/``.
"""

__version__ = "0.1.0"

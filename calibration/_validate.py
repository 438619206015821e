"""Checks of the tables the stages are given, with errors that name what is wrong and the fix."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from calibration._errors import InputError


def require_columns(frame: pd.DataFrame, columns: Sequence[str], what: str, fix: str | None = None) -> None:
    """Raise an InputError naming the columns of ``columns`` that the table ``what`` lacks.

    Parameters
    ----------
    frame : the table given.
    columns : the columns the stage reads.
    what : the table's name in the message, e.g. ``"trips"``.
    fix : what to do about it; default: give a table with ``columns``.
    """
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        msg = (f"the {what} table lacks column(s) {missing}; it has {list(frame.columns)}. "
               f"{fix or f'Give a table with {list(columns)}'}.")
        raise InputError(msg)


def reject_trips(trips: pd.DataFrame, bad: np.ndarray, problem: str, fix: str) -> None:
    """Raise an InputError naming the first trips where ``bad`` holds, if there are any."""
    if bad.any():
        shown = trips["trip_id"].iloc[np.flatnonzero(bad)[:5]].tolist()
        msg = f"{int(bad.sum())} trip(s) {problem}, e.g. trip_id {shown}; {fix}."
        raise InputError(msg)

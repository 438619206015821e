"""Units of time and the paper's time-of-day intervals, shared by the stages.

Every time in trajcal is in seconds since midnight of the simulated day (``_s``) unless
its name says hours (``_h``).
"""

from __future__ import annotations

HOUR_S = 3600.0
"""Seconds in one hour."""

DAY_S = 86_400.0
"""Seconds in one day."""

PAPER_INTERVALS_H: tuple[tuple[float, float], ...] = ((0, 7), (7, 10), (10, 15), (15, 19), (19, 22), (22, 24))
"""The paper's six time-of-day intervals in hours: warm-up, AM peak, midday, PM peak, PM late, night."""

PAPER_INTERVALS_S: tuple[tuple[float, float], ...] = tuple(
    (begin_h * HOUR_S, end_h * HOUR_S) for begin_h, end_h in PAPER_INTERVALS_H)
"""The paper's six time-of-day intervals, ``(begin_s, end_s)`` since midnight."""

MAIN_WINDOW_S: tuple[float, float] = (PAPER_INTERVALS_S[1][0], PAPER_INTERVALS_S[-2][1])
"""The paper's main window (07:00-22:00): its intervals without the warm-up and the night."""

"""One enum of outcomes for the whole product.

Data outcomes are results, not exceptions: every IMU sample pushed into the
mechanisation and every fix offered to the filter returns a :class:`Reason`.
The lowercase snake_case values are the strings every JSON and CSV output uses.
"""

import enum


class Reason(enum.StrEnum):
    """Why a sample or a fix was used or refused."""

    ACCEPTED = "accepted"
    # IMU samples
    NON_FINITE = "non_finite"
    TIME_NOT_INCREASING = "time_not_increasing"
    IMU_GAP = "imu_gap"
    OUT_OF_RANGE = "out_of_range"
    # fixes
    GATED = "gated"
    STALE = "stale"
    NUMERICAL_FAULT = "numerical_fault"

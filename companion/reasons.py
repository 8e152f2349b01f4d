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
    INCOMPLETE_SAMPLE = "incomplete_sample"
    # fixes offered to the filter
    GATED = "gated"
    STALE = "stale"
    NUMERICAL_FAULT = "numerical_fault"
    # photogrammetry: a frame that gives no fix
    LANDMARK_MISSING = "landmark_missing"
    LANDMARK_AMBIGUOUS = "landmark_ambiguous"
    OUT_OF_FRAME = "out_of_frame"
    TOO_SMALL = "too_small"
    BAD_IMAGE = "bad_image"
    NO_CONSISTENT_SOLUTION = "no_consistent_solution"
    AMBIGUOUS_SOLUTION = "ambiguous_solution"

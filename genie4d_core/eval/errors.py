"""Errors of the evaluation code: each says what was wrong with the input and what to do about it."""
from __future__ import annotations

from genie4d_core.errors import Genie4DError


class EvalError(Genie4DError):
    """An evaluation could not be computed from the given input."""


class TrajectoryInputError(EvalError):
    """A trajectory's arrays are malformed: wrong shape, NaN/inf, unsorted or duplicate stamps, zero quaternion."""


class AssociationError(EvalError):
    """Too few poses of the estimate and the reference could be matched by timestamp."""


class AlignmentError(EvalError):
    """The alignment (Umeyama) is ill-posed: too few, coincident or collinear positions."""


class DeltaError(EvalError):
    """An RPE delta is invalid or selects no pose pair."""

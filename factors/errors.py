"""The one error type of :mod:`evlcal.factors`.

``factors/`` imports gtsam and numpy only (dependencies point clients -> service ->
factors), so it cannot raise :class:`evlcal.service.errors.CalibrationError` itself.
It raises :class:`FactorInputError` (a ``ValueError``) with a message that names the
field and the offending value; the calibrator wraps it into ``CalibrationError``.
"""

from __future__ import annotations

__all__ = ["FactorInputError"]


class FactorInputError(ValueError):
    """Bad input to a factor or to the graph (shape, finiteness, definiteness)."""

"""The single exception type raised by :mod:`sb3_drdt3.data` for bad input (the checks are in
:mod:`sb3_drdt3.data.checks`)."""

from __future__ import annotations


class DatasetError(ValueError):
    """Raised when a dataset, a data source or an environment cannot be used as given.

    Every message names what is wrong and how to fix it. It subclasses :class:`ValueError`
    so that code catching ``ValueError`` keeps working.
    """

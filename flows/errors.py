"""The errors of the jobs, one per concern; all are MatlensError, which the CLI turns into one
sentence and exit status 2."""

from matlens.schemas.errors import MatlensError


class LogError(MatlensError):
    """A log file or session folder that is missing, damaged or not what was asked for."""


class FlowError(MatlensError):
    """A flow file, a stage parameter or a run folder that cannot be run or read as asked."""


class SourceError(MatlensError):
    """A recording, camera, bag, TUM folder or simulation request that cannot become a session."""


class ReportError(MatlensError):
    """An evaluation, diff, view or export that the given runs cannot answer."""


class TrainError(MatlensError):
    """Training data or options that cannot make a model."""

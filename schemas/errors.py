"""The base of every error matlens raises on bad input: the CLI prints its message as one
sentence and exits 2. Each layer has its own subclass (WireError here, StageError and ModelError
in stages, LogError, FlowError, SourceError and ReportError in flows), so a library user can catch
one layer or all of them."""


class MatlensError(Exception):
    """Bad input or a damaged file: the message names what is wrong and what to do."""


class WireError(MatlensError, ValueError):
    """A message or message definition that does not follow its type."""

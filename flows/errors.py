"""The one exception the CLI turns into a single sentence and exit status 2."""


class UserError(Exception):
    """Bad input: the message names what is wrong and what to do."""

"""The errors a command reports as one line and exit status 2 (see tabjax.cli)."""


class UsageError(ValueError):
    """Bad input from the command line or a definition file."""


class DefinitionError(UsageError):
    """A bad definition file or override: the message names the file and the key."""


class OutputError(UsageError):
    """An output path that cannot be created or written: the message names it."""


class ResultsError(UsageError):
    """Sweep outputs that cannot be loaded, or a missing analysis library: the message names the
    directory, file or library."""

"""The exceptions lineslam raises on bad input. The CLI maps them to one line and an exit code."""


class LineslamError(Exception):
    """Base of every error that is the user's input, not a bug in lineslam.

    Its message is always one line: text quoted from the input (a topic type read from a
    corrupt metadata.yaml, a field of a log) may hold line breaks, which become spaces.
    """

    def __str__(self) -> str:
        return " ".join(super().__str__().splitlines())


class ConfigError(LineslamError):
    """A configuration value or file is invalid."""


class SourceError(LineslamError):
    """A data source (log, bag, folder) is missing, truncated, corrupt or of an unknown kind."""


class OutputError(LineslamError):
    """The results could not be written."""


class DependencyError(LineslamError):
    """An optional dependency (an extra) is needed but not installed."""


def require(module: str, extra: str) -> object:
    """Import an optional dependency lazily, with an install hint when it is missing."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise DependencyError(
            f"{module} is not installed; install it with: pip install 'lineslam[{extra}]'"
        ) from err

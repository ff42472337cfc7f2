"""The one exception type the library raises for bad input; the CLI prints its message."""


class BrdfError(ValueError):
    """Bad input or options: the message names the file, line, column or parameter."""

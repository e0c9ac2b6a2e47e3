"""The one exception type the CLI turns into a one-line message and exit status 2 (file readers that raise it:
`imupose.core.fileio`)."""


class InputError(ValueError):
    """A problem with user input (file, argument, shape); the message names it and the problem."""

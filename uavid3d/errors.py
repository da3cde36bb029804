"""Exception types shared by every module. The CLI prints an :class:`InputError` as one line
(no traceback) and exits with code 2; library code raises, it never calls ``sys.exit``."""


class UavidError(Exception):
    """Base class of uavid3d's own errors."""


class InputError(UavidError, ValueError):
    """Bad input: a file that is missing, malformed or inconsistent, or a bad argument. The
    message names the file (or option) and the problem."""

"""User-facing errors of the training side: the CLI prints their message on one line and exits non-zero."""


class VxpError(Exception):
    """Bad input or a failed precondition that the user can fix; never a bug."""


class DatasetError(VxpError):
    """A place-dataset folder that does not follow the format; the message names the file and line."""

"""The one error type the command line reports as a single line (exit 2)."""


class UserError(Exception):
    """Bad input: a file, key or value that is not what was expected. The
    message names the file/key, the expected and the actual value."""

"""The one error type that user-facing commands turn into a one-line message."""


class NeuroLocError(Exception):
    """A problem with user input (a file, an argument, a dataset) that names what is wrong."""


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message, or its type name when it has none."""
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__

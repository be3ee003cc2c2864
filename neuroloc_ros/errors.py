"""The one error type that user-facing commands turn into a one-line message."""


class NeuroLocError(Exception):
    """A problem with user input (a file, an argument, a dataset) that names what is wrong."""

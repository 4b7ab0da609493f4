"""User-facing errors: the CLI prints their message on one line and exits with code 2."""


class DimdeError(Exception):
    """A problem with the user's input, model bundle or environment (not a bug)."""


class BundleError(DimdeError):
    """A model bundle is missing, tampered with, or of the wrong format version."""


class InputError(DimdeError):
    """An input video, image or folder cannot be read."""

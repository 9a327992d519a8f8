"""The review page's errors, apart from its server so the command line can catch them without
loading an HTTP server."""


class ClipsIndexError(ValueError):
    """A clips index that cannot be served; the message names the row or file."""


class NoRenderRecords(ClipsIndexError):
    """The workspace has no render records yet: nothing to review."""

"""User-facing error type.

Every public entry point validates its inputs on the host and raises
:class:`JaxraceError` with a message that names the bad file, line or value.
The CLI turns it into one line on stderr and a non-zero exit, without a
traceback.
"""


class JaxraceError(ValueError):
    """A user mistake: bad input, a missing file, an unknown name."""

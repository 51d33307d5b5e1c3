"""The CLI's one error type, in its own module so that the command modules need not import the
package that lists them."""
from __future__ import annotations


class UsageError(ValueError):
    """A bad flag value or input file; printed as one line, exit code 2."""

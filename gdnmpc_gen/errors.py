"""The tool's own error types: every failure a user can cause is one of these."""

from __future__ import annotations


class GdnmpcError(Exception):
    """Base of every error the tool raises on purpose (CLI exit code 2)."""


class SpecError(GdnmpcError):
    """A spec that cannot be accepted; names the file, the key path and the line."""

    def __init__(self, message: str, *, file: str | None = None, key: str | None = None,
                 line: int | None = None):
        self.file, self.key, self.line, self.reason = file, key, line, message
        where = []
        if file:
            where.append(str(file) + (f":{line}" if line else ""))
        if key:
            where.append(f"key '{key}'")
        super().__init__((": ".join([", ".join(where), message])) if where else message)


class DerivationError(GdnmpcError):
    """The symbolic stage cannot proceed (e.g. a function not analytic at x-bar)."""


class EmitError(GdnmpcError):
    """A template failed to render; names the template and line."""

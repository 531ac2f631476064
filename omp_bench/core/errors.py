"""User-facing errors: the CLI turns these into a one-line message and exit code 2 (no traceback)."""


class UserError(Exception):
    """Bad input from the user: an unknown name, a malformed value, a missing or corrupt file."""


def unknown(kind: str, value: object, allowed) -> UserError:
    """The standard 'unknown X' error: names the bad value and lists what is allowed."""
    allowed = sorted(allowed)
    shown = ", ".join(map(str, allowed[:60])) + (" ..." if len(allowed) > 60 else "")
    return UserError(f"unknown {kind} {value!r}; allowed: {shown}")

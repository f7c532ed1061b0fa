"""The one error hierarchy of fleetloc (DESIGN.md section 4)."""


class FleetlocError(Exception):
    """Root of every error fleetloc raises on purpose."""


class ValidationError(FleetlocError, ValueError):
    """An observation (or a config value) is malformed; the message names the field and the value."""

    def __init__(self, field: str, value: object, reason: str) -> None:
        self.field = field
        self.value = value
        self.reason = reason
        super().__init__(f"{field}={value!r}: {reason}")


class DecodeError(FleetlocError, ValueError):
    """A wire payload could not be decoded into an observation."""


def one_line(text: object) -> str:
    """An error's text on one line (its whitespace runs, newlines included, as single spaces)."""
    return " ".join(str(text).split())


def clip(text: str, n: int = 150) -> str:
    """`text` cut to at most n characters, "..." marking the cut."""
    return text if len(text) <= n else text[:n - 3] + "..."

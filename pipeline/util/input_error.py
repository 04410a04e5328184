"""Input errors of the pipeline: one line that names the file, the record and the field.

`InputError` is the pipeline's `sim.errors.UserError`: the CLI prints `error: <message>` and
exits with code 2 without a traceback. Anything else is a bug.
"""

from __future__ import annotations

from dataclasses import dataclass

from sim.errors import UserError


@dataclass(frozen=True)
class RecordLocation:
    """Where a record lives: file path, record index in the file, byte offset of its header."""

    path: str
    record: int | None = None
    offset: int | None = None

    def describe(self) -> str:
        parts = [self.path]
        if self.record is not None:
            parts.append(f"record {self.record}")
        if self.offset is not None:
            parts.append(f"byte offset {self.offset}")
        return ": ".join(parts[:1]) + ("" if len(parts) == 1 else ": " + ", ".join(parts[1:]))


class InputError(UserError):
    """Bad user input (data file, option, store). The message is a single line."""

    def __init__(
        self,
        message: str,
        location: RecordLocation | None = None,
        feature: str | None = None,
    ) -> None:
        self.reason = message
        self.location = location
        self.feature = feature
        super().__init__(self.one_line())

    def one_line(self) -> str:
        head = self.location.describe() + ": " if self.location is not None else ""
        feat = f"feature '{self.feature}': " if self.feature is not None else ""
        return (head + feat + self.reason).replace("\n", " ")

    def __reduce__(self):  # keep the fields across process boundaries (ingest workers)
        return (InputError, (self.reason, self.location, self.feature))

    def at(self, location: RecordLocation) -> InputError:
        """The same error, attributed to a record location (keeps an existing feature name)."""
        return InputError(self.reason, location=location, feature=self.feature)

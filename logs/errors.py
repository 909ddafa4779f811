"""Exception hierarchy of ``logs``; every message names the file and, where known, topic, field and time."""

from __future__ import annotations


class LogError(Exception):
    """Base of every error raised while reading or writing a field log."""

    def __init__(
        self,
        message: str,
        *,
        path: str | None = None,
        topic: str | None = None,
        field: str | None = None,
        t_ns: int | None = None,
    ) -> None:
        self.path, self.topic, self.field, self.t_ns = path, topic, field, t_ns
        where = []
        if path is not None:
            where.append(str(path))
        if topic is not None:
            where.append(f"topic {topic}")
        if field is not None:
            where.append(f"field {field}")
        if t_ns is not None:
            where.append(f"t={t_ns / 1e9:.3f} s")
        prefix = ": ".join([", ".join(where)]) + ": " if where else ""
        super().__init__(prefix + message)
        self.message = message


class LogOpenError(LogError):
    """The file is missing, empty, or not an MCAP file."""


class LogFormatError(LogError):
    """A record or message does not follow the MCAP format or the field-log contract."""


class LogWriteError(LogError):
    """An output could not be written (exists without --force, disk error, bad message)."""


class LogWarning(UserWarning):
    """A recoverable problem in a log (undecodable channel, bad chunk, truncation, a dropped transform)."""

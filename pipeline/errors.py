"""One exception root. Every user-facing error names the problem and the fix in one line."""

from __future__ import annotations


def first_line(e: BaseException) -> str:
    """``Type: first line of the message``, for wrapping a third-party error into one of ours."""
    text = str(e).strip()
    return f"{type(e).__name__}: {text.splitlines()[0] if text else ''}".rstrip(": ")


class LongdpmError(Exception):
    """Base of every error the CLI turns into one line and exit code 1."""


class ConfigError(LongdpmError):
    """A bad param, unknown key, or invalid value in the configuration."""


class InputError(LongdpmError):
    """A problem with an input log or file: missing, not an MCAP, truncated, missing or ambiguous topic."""


class ArtifactError(LongdpmError):
    """A run directory artifact is missing, incomplete or inconsistent."""


class PredictionError(LongdpmError):
    """A predictor produced unusable output (NaN/inf, wrong shape)."""

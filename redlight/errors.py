"""The project's error classes. Every error redlight raises for bad input (a file, a sample, a config key
or value) derives from ``RedlightError`` and names what is wrong; the CLI prints exactly these as one-line
messages, and anything else (a bug) keeps its traceback. Each also derives from the matching built-in
(ValueError, KeyError, FileNotFoundError, ...) so callers may catch either."""

from __future__ import annotations


class RedlightError(Exception):
    """Base of every bad-input error redlight raises."""


class ConfigError(RedlightError, ValueError):
    """A config value is out of range or inconsistent; the message names the key."""


class ConfigKeyError(RedlightError, KeyError):
    """A config key, registry name or required batch field is missing or unknown; the message names it."""

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0]) if self.args else ""


class InputNotFoundError(RedlightError, FileNotFoundError):
    """A file or directory the user named does not exist; the message names the path."""

"""The one error hierarchy of gelstream.

This module is a leaf: every subpackage may import it (it imports nothing of
ours), so ``analysis`` and ``sim`` stay independent of ``stream``.
"""


class GelstreamError(Exception):
    """Base class of every error gelstream raises on purpose."""


class ConfigError(GelstreamError, ValueError):
    """A parameter, scene key or command-line option has a value we cannot use.

    The message names the parameter, the value and the fix.
    """


class InputError(GelstreamError, ValueError):
    """Input data (a TIFF, a frame, an array) cannot be read or used."""


class ProtocolError(GelstreamError):
    """A message on the wire breaks the contract (header, buffer, schema version)."""


class OutputExistsError(GelstreamError, FileExistsError):
    """An output file already exists and ``overwrite`` was not asked for."""


def bad_value(name: str, value: object, fix: str) -> ConfigError:
    """Build a `ConfigError` whose message names the parameter, the value and the fix.

    Parameters
    ----------
    name : str
        The parameter's name as the user spells it.
    value : object
        The offending value.
    fix : str
        What to do instead, as a short imperative sentence fragment.

    Returns
    -------
    ConfigError
        Ready to ``raise``.
    """
    return ConfigError(f"{name}={value!r}: {fix}")

"""The project's one error family, and the one table of what each error means to a caller.

Every error raised on purpose is a :class:`GeolocError`. Its class decides the CLI's exit code
(``geoloc`` prints the message on one line, no traceback) and the API's HTTP status;
:data:`CODES` is the only place that decides it. The built-in base each error also has
(``ValueError``, ``RuntimeError``) is kept so that existing ``except ValueError`` still works.
"""

from __future__ import annotations


class GeolocError(Exception):
    """Base of every error the project raises on purpose; the message is the whole story."""


class InputError(GeolocError, ValueError):
    """What was given cannot be used: files, archives, options, datasets, tile folders."""


class TooLargeError(InputError):
    """The input is over a configured cap (upload size, zip members, inflated bytes)."""


class UnsupportedInputError(InputError):
    """The input is not of a kind we read (an upload that is no zip)."""


class StageError(GeolocError, RuntimeError):
    """A stage cannot produce its output from input that was valid."""


class ReconstructionError(StageError):
    """The scene has no usable 3-D reconstruction (SfM, ground plane or virtual camera failed):
    the pipeline falls back to retrieval from the drone images alone."""


class StateError(GeolocError, RuntimeError):
    """Stored state refuses the request: a gallery of another extractor, unknown tiles,
    corrupt or mismatched files."""


class StorageError(GeolocError, OSError):
    """Writing what we were given failed on our side (disk full, permissions)."""


class ServiceError(GeolocError, RuntimeError):
    """Another part of the service (database, broker, snapshot store) did not answer as it
    must."""


# class -> (CLI exit code, HTTP status). Looked up along the MRO: the most specific row wins.
# Exit code 1: the run failed on what it was given or found; 2 stays click's usage error (a
# flag refused before anything ran); 74 / 75 are sysexits' EX_IOERR / EX_TEMPFAIL: our side
# failed, a retry may succeed.
CODES: dict[type[GeolocError], tuple[int, int]] = {
    TooLargeError: (1, 413),
    UnsupportedInputError: (1, 415),
    InputError: (1, 422),
    StateError: (1, 409),
    StageError: (1, 422),
    StorageError: (74, 503),
    ServiceError: (75, 503),
    GeolocError: (1, 500),
}


def _codes(exc: BaseException) -> tuple[int, int]:
    for cls in type(exc).__mro__:
        if cls in CODES:
            return CODES[cls]  # type: ignore[index]
    return 1, 500


def exit_code(exc: BaseException) -> int:
    """The CLI exit code for ``exc``."""
    return _codes(exc)[0]


def http_status(exc: BaseException) -> int:
    """The HTTP status the API answers ``exc`` with."""
    return _codes(exc)[1]

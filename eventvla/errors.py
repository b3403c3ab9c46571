"""The house's errors: one base with an exit code, below every package.

Library code raises a subclass of :class:`EventvlaError` whose message names the file, the field and
what was expected; each stage defines its own subclass (``LogError``, ``BuildEventsError``,
``DecoderError``, ``BundleError``, ...). The CLI catches :class:`EventvlaError` in one place
(:func:`eventvla.cli.common.execute`), prints the message without a traceback and exits with the
error's ``exit_code``. Anything else is a bug and keeps its traceback.

Exit codes (the importer adds 3 and 4 for imports that succeeded with loss or skips):

| code | meaning |
|---|---|
| 0 | success |
| 1 | bad input: a file, a field or a value (:class:`InputError`, :class:`MissingInputError`) |
| 2 | configuration or usage error: unknown key, bad option, output exists (:class:`UsageError`) |
| 5 | a closed-loop run whose runtime stopped safely (repeated inference failures, a dead worker): the outputs are written (:class:`RuntimeStoppedError`) |

Usage:
    from eventvla.errors import InputError

    class BuildEventsError(InputError):
        '''A dataset or checkpoint that build-events cannot use.'''

    raise BuildEventsError(f"{root}/meta/info.json: fps {fps}, expected {expected}")
"""

from __future__ import annotations

EXIT_OK = 0
EXIT_BAD_INPUT = 1
EXIT_USAGE = 2
EXIT_RUNTIME_STOPPED = 5


class EventvlaError(Exception):
    """An error the user can act on; reported by the CLI without a traceback.

    Args:
        message: What is wrong, naming the file, the field and what was expected.
        exit_code: The process exit code (default: the class's ``exit_code``).
    """

    exit_code: int = EXIT_BAD_INPUT

    def __init__(self, message: str, exit_code: int | None = None):
        super().__init__(message)
        if exit_code is not None:
            self.exit_code = int(exit_code)

    def __reduce__(self):  # keeps message and exit code when a worker process sends the error back
        return (type(self), (str(self), self.exit_code))


class InputError(EventvlaError, ValueError):
    """A file, a field or a value that a stage cannot use (exit code 1)."""


class MissingInputError(EventvlaError, FileNotFoundError):
    """A file or folder a stage needs does not exist (exit code 1); the message says what makes it."""


class UsageError(InputError):
    """A configuration or usage error: an unknown key, a bad value of an option (exit code 2)."""

    exit_code = EXIT_USAGE


class OutputExistsError(EventvlaError, FileExistsError):
    """The output already exists and the stage does not overwrite it (exit code 2)."""

    exit_code = EXIT_USAGE


class RuntimeStoppedError(EventvlaError):
    """Trials whose runtime stopped safely (exit code 5); their records and summary were written."""

    exit_code = EXIT_RUNTIME_STOPPED

"""Exit codes of ``eventvla import-logs`` and the error a bad log raises.

Modelled on ``mcap recover``: 0 nothing lost, 3 recovered with loss, other non-zero codes failures.

| code | meaning |
|---|---|
| 0 | every log imported, nothing lost |
| 1 | a log is bad (unreadable, missing topic, bad values...): nothing written |
| 2 | configuration or usage error (unknown key, output exists): nothing written |
| 3 | imported, but data was lost recovering a damaged log (truncated file, corrupt chunk of an MCAP or ROS 1 bag, damaged rows of a rosbag2 sqlite3 file) |
| 4 | imported, but bad logs or episodes were skipped (``skip_bad=true``), listed in the summary |
"""

from __future__ import annotations

from eventvla.errors import EXIT_BAD_INPUT, EXIT_OK, EXIT_USAGE, InputError

__all__ = ["EXIT_BAD_INPUT", "EXIT_OK", "EXIT_RECOVERED_WITH_LOSS", "EXIT_SKIPPED", "EXIT_USAGE", "LogError"]

EXIT_RECOVERED_WITH_LOSS = 3
EXIT_SKIPPED = 4
#: The line ``eventvla import-logs`` ends with when the import succeeded with a non-zero code.
EXIT_REASONS = {
    EXIT_RECOVERED_WITH_LOSS: "imported, but data was lost recovering damaged log(s) (listed above; "
                              "import_summary.json 'losses')",
    EXIT_SKIPPED: "imported, but bad logs or episodes were skipped (listed above; import_summary.json 'skipped')",
}


class LogError(InputError):
    """A log (or one episode of it) cannot be imported; the message names the file and the problem."""

    def __init__(self, path: str, problem: str, episode: int | None = None):
        where = f"{path} (episode {episode} of the log)" if episode is not None else str(path)
        super().__init__(f"{where}: {problem}")
        self.path = str(path)
        self.problem = problem
        self.episode = episode

    def __reduce__(self):  # keeps the fields when a worker process sends the error back
        return (LogError, (self.path, self.problem, self.episode))

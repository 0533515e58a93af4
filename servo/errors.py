"""The servo package's exceptions and the command line's exit codes.

::

    ServoError
     +-- InputError (ValueError)    input a command cannot use: exit code 2
     |    +-- ConfigError           a config file: every problem, one line each
     |    +-- StationError          a config whose drives cannot make a station
     |    +-- SimInputError         a simulation that cannot be run as asked (servo.app.sim)
     |    +-- ReplayError           a recording that cannot be replayed (servo.app.replay)
     |    +-- ReportError           a folder a report cannot be made from (servo.report.page)
     +-- WorkerError (RuntimeError) a process of the run's own (camera, recording) failed,
                                    or was used out of turn: a defect, exit code 1

The drivers' and the estimator's own trees (`drivers.can.errors.CanError`,
`drivers.camera.CameraError`, `estimator.errors.EstimatorError`) stay theirs: the command
line maps each to its exit code in one place (`servo.app.cli`). Expected outcomes (no marker
seen, a drive fault) are values, not exceptions.
"""

from __future__ import annotations

__all__ = ["EXIT_BAD_INPUT", "EXIT_FAULT", "EXIT_INTERNAL", "EXIT_INTERRUPTED", "EXIT_OK",
           "ConfigError", "InputError", "ServoError", "StationError", "WorkerError"]

# the shell's exit codes: ok, a defect, bad input, a fault during a run, interrupted
EXIT_OK, EXIT_INTERNAL, EXIT_BAD_INPUT, EXIT_FAULT, EXIT_INTERRUPTED = 0, 1, 2, 3, 130


class ServoError(Exception):
    """The root of the servo package's exceptions."""


class InputError(ServoError, ValueError):
    """Input a command cannot use (one line, exit code 2)."""


class ConfigError(InputError):
    """A configuration that cannot be used; ``errors`` holds one line per problem."""

    def __init__(self, errors: list[str]) -> None:
        super().__init__("\n".join(errors))
        self.errors = errors


class StationError(InputError):
    """A config from which no station can be built (its drives do not cover the joints)."""


class WorkerError(ServoError, RuntimeError):
    """A worker process of the run (the sim camera, the recording's writer) failed, died or
    was used out of turn."""

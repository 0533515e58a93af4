"""The shell's exit codes, and its one exception for bad input, under which each command's
own is drawn:

::

    ValueError
     +-- InputError          files, folders, recordings or options a command cannot use
          +-- ReplayError    (replay) a recording that cannot be replayed
          +-- ReportError    (report) a folder a report cannot be made from
          +-- SimInputError  (sim) a simulation that cannot be run as asked

The CLI turns any of them into one line and exit code 2; the image commands raise
`InputError` itself.
"""

__all__ = ["EXIT_BAD_INPUT", "EXIT_FAULT", "EXIT_INTERNAL", "EXIT_INTERRUPTED", "EXIT_OK",
           "InputError"]

# the shell's exit codes: ok, a defect, bad input, a fault during a run, interrupted
EXIT_OK, EXIT_INTERNAL, EXIT_BAD_INPUT, EXIT_FAULT, EXIT_INTERRUPTED = 0, 1, 2, 3, 130


class InputError(ValueError):
    """Input a command cannot use (one line, exit code 2)."""

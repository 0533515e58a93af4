"""The application: control core (loop, law, smoothing, supervisor) and, in ``servo.app``,
the shell that composes and reports (CLI, configuration, benchmarks)."""

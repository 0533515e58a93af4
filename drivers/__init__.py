"""Everything that touches hardware, each behind a small abstract base, and ``drivers.sim``,
their simulated twins. Only ``drivers.sim`` may import ``estimator``."""

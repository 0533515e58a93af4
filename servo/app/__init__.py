"""The shell: configuration loading, the ``endoservo`` CLI, benchmarks."""

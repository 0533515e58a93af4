"""A run's report: its files read back (`page.load_run`), the plots, the one-page HTML."""

"""Reporting results: statistics (Welch tests, confidence bands), figures, the sweep report, run-folder plots
and the provenance of a result."""

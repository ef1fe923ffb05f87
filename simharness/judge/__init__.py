"""The closed-loop judge: route suites, episode scoring, reports, and `edge-run`."""

"""pemjax.analysis: statistics over seeds and the comparison of runs."""

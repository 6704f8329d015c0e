"""pemjax.host: the host side of a run: the training loop, checkpoints, run directories, metrics logs, progress, dashboards, the NaN guard, devices and processes, atomic files."""

"""pemjax.core: the device math every family uses: PEM, networks, distributions, rollouts and GAE, value normalisation."""

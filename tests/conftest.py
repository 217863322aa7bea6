from safeswarm.runtime import configure_jax

configure_jax(host_devices=2)  # two XLA CPU devices, for the data-parallel tests

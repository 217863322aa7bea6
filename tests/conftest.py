from safeswarm.runtime import configure_jax

configure_jax()

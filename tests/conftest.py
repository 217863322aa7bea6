from safeswarm.runtime import configure_jax

# Two XLA CPU devices, for the data-parallel tests. No persistent compilation cache in the test
# process: twice in CI the whole suite died with a segmentation fault inside XLA's executable
# (de)serialisation for that cache (jax/_src/compilation_cache.py, during the learning test's
# evaluation, after ~10 minutes of other tests), while the same test alone passed. Programs
# compile afresh here; the command-line tools keep the cache.
configure_jax(host_devices=2, persistent_cache=False)

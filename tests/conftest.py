import pytest

from safeswarm.runtime import configure_jax, release_compiled_programs_if_crowded

configure_jax(host_devices=2)  # two XLA CPU devices, for the data-parallel tests


@pytest.fixture(autouse=True)
def _bounded_compiled_programs():
    # The suite compiles hundreds of programs in one process; without this it reaches the
    # kernel's memory-mapping limit and XLA segfaults (see release_compiled_programs_if_crowded).
    yield
    release_compiled_programs_if_crowded()

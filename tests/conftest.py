import pytest
from hypothesis import HealthCheck, settings

settings.register_profile(
    "default", max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile("default")


def pytest_configure(config: pytest.Config) -> None:
    """Compile (the first run on a machine) or load the compiled control step before the
    tests, so that every controller of the suite runs it (not the pure-Python fallback
    while a background compilation runs) and results do not depend on timing. Under
    pytest-xdist only the controlling process compiles; its workers start after it and
    load the cache."""
    from flatvpc.control.compiled import compile_now
    from flatvpc.control.compiled.jit import UNAVAILABLE

    if UNAVAILABLE is None:
        compile_now()
